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
import { StreamPlayer } from '../audio/streamPlayer';
import { FapDecoder, type AudioChunk, type FapFrames, type FapStream } from './codec';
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

  /** `latency` = the speaker's algorithmic latency (s), the floor of the playout delay. */
  constructor(ctx: AudioContext, readonly faps: FapStream, audioRate: number, readonly latency: number, margin = 0.06) {
    this.decoder = new FapDecoder(faps);
    this.fapIds = [...faps.fapIds];
    this.jitter = new JitterBuffer({ nFaps: this.fapIds.length, capacity: 512 });
    this.delay = new DelayEstimator({ floor: latency, margin, windowSeconds: 3, ceiling: Math.max(0.6, latency + margin) });
    this.player = new StreamPlayer(ctx, audioRate || faps.sampleRate, this.delay.delay);
    this.player.onRewind = (t) => this.jitter.rewind(t);
  }

  /** One relayed chunk; `firstSample` = ParticipantAudio.first_sample (exact as a number up to 2^53 samples). */
  onAudio(chunk: AudioChunk, firstSample: bigint | number): void {
    const n = chunk.samples.length >>> 1;
    if (n === 0) return;
    const first = Number(firstSample);
    const gap = first - this.player.samples;
    if (gap < 0) { this.stale++; return; } // would overlap what is scheduled (never sent by a correct server)
    if (gap > 0) {
      if (this.expected !== null) { // not the first chunk: relayed chunks were lost
        this.lost += Math.max(1, chunk.sequence - this.expected);
        this.lostSamples += gap;
      }
      this.player.skip(gap); // a late joiner starts at its first chunk's place
    }
    this.expected = chunk.sequence + 1;
    this.player.play(chunk.samples);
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

  close(): void { this.player.close(); }
}
