// Everything needed to hear and see one other participant in sync: their relayed audio on a StreamPlayer (which
// is also their playout clock), their FAP frames decoded with their FapStream (FapDecoder: keyframes for late
// joiners) into a jitter buffer keyed by their audio time, and an adaptive playout delay that follows the
// frames' headroom.
//
// Timeline: frame n depicts their sample n × frame_period_samples, counted in their FAP time base — the samples
// the server synthesised for them. Every ParticipantAudio carries that index (first_sample), so each chunk is
// played exactly at its place: from the first chunk a receiver gets (late joiners too), after chunks lost in a
// drop-oldest queue (the gap is skipped by exactly the missing samples), and across a mute (muted audio is not
// in the time base: first_sample continues, only the sequence jumps; the playout scheduler re-anchors after the
// silence). The playout delay's floor is the speaker's own algorithmic latency (Participant.
// algorithmic_latency_samples), since their frame for sample t exists only once their audio up to t + that
// latency reached the server.
import { OpusPlayoutDecoder } from '../audio/opusCodec';
import { StreamPlayer } from '../audio/streamPlayer';
import { FapDecoder, SampleEncoding, type AudioChunk, type FapFrames, type FapStream } from './codec';
import { opusSamplesAt, parseOpusPacket } from './opus';
import { DelayEstimator } from './delayEstimator';
import { JitterBuffer } from './jitterBuffer';

export class RemoteStream {
  readonly decoder: FapDecoder;
  readonly jitter: JitterBuffer;
  readonly player: StreamPlayer;
  readonly delay: DelayEstimator;
  readonly fapIds: number[];
  frames = 0;
  /** Chunks that overlapped audio already scheduled (first_sample behind the timeline): not played. */
  stale = 0;
  /** Chunks missing before a jump of first_sample (lost in a drop-oldest queue); `lostSamples` were skipped. */
  lost = 0;
  lostSamples = 0;
  lastHeadroom = NaN;
  private expected: number | null = null;
  /** Their voice in Opus (Participant.audio_encoding): decoded by WebCodecs, then placed like PCM. */
  private readonly opus: OpusPlayoutDecoder<{ first: number; sequence: number; arrived: number }> | null = null;
  /** Opus packets that did not parse or decode (skipped: their time stays silent). */
  badPackets = 0;
  /** Longest wait of an Opus packet for its decoded audio (s). */
  decodeLag = 0;

  /** `latency` = the speaker's algorithmic latency (s) + the FAP batching I receive: the floor of the delay. */
  constructor(ctx: AudioContext, readonly faps: FapStream, audioRate: number, readonly latency: number, margin = 0.06,
    readonly audioEncoding: SampleEncoding = SampleEncoding.PCM16LE) {
    this.decoder = new FapDecoder(faps);
    this.fapIds = [...faps.fapIds];
    this.jitter = new JitterBuffer({ nFaps: this.fapIds.length, capacity: 512 });
    this.delay = new DelayEstimator({ floor: latency, margin, windowSeconds: 3, ceiling: Math.max(0.6, latency + margin) });
    this.player = new StreamPlayer(ctx, audioRate || faps.sampleRate, this.delay.delay);
    this.player.onRewind = (t) => this.jitter.rewind(t);
    if (audioEncoding === SampleEncoding.OPUS) {
      this.opus = new OpusPlayoutDecoder(this.player.rate, (pcm, rate, meta) => {
        const n = Math.round((pcm.length * this.player.rate) / rate);
        this.place(meta.first, meta.sequence, n, () => this.player.playFloat(pcm, rate, meta.arrived));
        // The decoder's output can come late (its callbacks wait behind rendering on a busy page): a chunk due
        // before it was decoded reports the delay it needed, like a late frame, so the delay covers decoding too.
        const ctxNow = this.player.ctx.currentTime, due = this.player.scheduler.anchor + meta.first / this.player.rate;
        this.decodeLag = Math.max(this.decodeLag, ctxNow - meta.arrived);
        if (Number.isFinite(due) && due < ctxNow + this.player.scheduler.minLead) {
          const d = this.delay.observe(this.player.scheduler.delay + (ctxNow + this.player.scheduler.minLead - due), performance.now() / 1000);
          if (d > this.player.scheduler.delay + 0.01) this.player.setDelay(d);
        }
      }, () => { this.badPackets++; });
    }
  }

  /** One relayed chunk; `firstSample` = ParticipantAudio.first_sample (exact as a number up to 2^53 samples). */
  onAudio(chunk: AudioChunk, firstSample: bigint | number): void {
    const first = Number(firstSample);
    if (this.opus) {
      const info = parseOpusPacket(chunk.samples);
      if (typeof info === 'string' || info.stereo) { this.badPackets++; return; }
      this.opus.decode(chunk.samples, opusSamplesAt(info, this.player.rate), { first, sequence: chunk.sequence, arrived: this.player.ctx.currentTime });
      return;
    }
    const n = chunk.samples.length >>> 1;
    if (n === 0) return;
    this.place(first, chunk.sequence, n, () => this.player.play(chunk.samples));
  }

  /** A chunk of `n` samples at its place `first` on the timeline (skipping what was lost), then `play` it. */
  private place(first: number, sequence: number, n: number, play: () => void): void {
    if (n === 0) return;
    const gap = first - this.player.samples;
    if (gap < 0) { this.stale++; return; } // would overlap what is scheduled (never sent by a correct server)
    if (gap > 0) {
      if (this.expected !== null) { // not the first chunk: relayed chunks were lost
        this.lost += Math.max(1, sequence - this.expected);
        this.lostSamples += gap;
      }
      this.player.skip(gap); // a late joiner starts at its first chunk's place
    }
    this.expected = sequence + 1;
    play();
  }

  onFaps(msg: FapFrames): void {
    const got = this.decoder.push(msg);
    if (!got) return;
    const nf = this.decoder.nFaps, count = got.values.length / nf, rate = this.faps.sampleRate;
    const audible = this.player.now();
    for (let i = 0; i < count; i++) {
      const t = this.decoder.frameSample(got.firstFrame + i) / rate;
      this.jitter.push(t, got.values, i * nf);
      this.lastHeadroom = t - audible;
    }
    this.frames += count;
    if (Number.isFinite(audible)) {
      const d = this.delay.observe(this.player.scheduler.delay - this.lastHeadroom, performance.now() / 1000);
      if (d > this.player.scheduler.delay + 0.01 || d < this.player.scheduler.delay - 0.05) this.player.setDelay(d);
    }
  }

  close(): void { this.opus?.close(); this.player.close(); }
}
