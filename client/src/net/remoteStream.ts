// Everything needed to hear and see one other participant in sync: their relayed audio on a StreamPlayer (which
// is also their playout clock), their FAP frames decoded with their FapStream (FapDecoder: keyframes for late
// joiners) into a jitter buffer keyed by their audio time, and an adaptive playout delay that follows the
// frames' headroom.
//
// Timeline: frame n depicts their relayed sample n × frame_period_samples, counted from the first sample of their
// session. A receiver present from their first chunk (sequence 0) counts samples exactly. A late joiner cannot
// know how many samples came before (ParticipantAudio carries no sample index): it waits for the first decoded
// FAP message and places the next chunk at (last frame + ½) × period + latency — the server relays each chunk,
// then the frames its synthesis finalised — which is right to within half a frame period.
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
  /** Audio chunks dropped before the timeline was known (late join). */
  waited = 0;
  /** Chunks missing from the sequence (lost in a drop-oldest queue); their time was skipped. */
  lost = 0;
  lastHeadroom = NaN;
  muted = false;
  private expected: number | null = null;
  private aligned = false;
  private meanChunk = 0;

  constructor(ctx: AudioContext, readonly faps: FapStream, audioRate: number, readonly latency: number, margin = 0.06) {
    this.decoder = new FapDecoder(faps);
    this.fapIds = [...faps.fapIds];
    this.jitter = new JitterBuffer({ nFaps: this.fapIds.length, capacity: 512 });
    this.delay = new DelayEstimator({ floor: latency, margin, windowSeconds: 3, ceiling: Math.max(0.6, latency + margin) });
    this.player = new StreamPlayer(ctx, audioRate || faps.sampleRate, this.delay.delay);
    this.player.onRewind = (t) => this.jitter.rewind(t);
  }

  onAudio(chunk: AudioChunk): void {
    const n = chunk.samples.length >>> 1;
    if (this.expected === null) this.aligned = chunk.sequence === 0;
    else if (chunk.sequence > this.expected && !this.muted && this.aligned) {
      const missing = chunk.sequence - this.expected;
      this.lost += missing;
      this.player.skip(Math.round(missing * (this.meanChunk || n)));
    }
    this.expected = chunk.sequence + 1;
    this.meanChunk = this.meanChunk ? this.meanChunk + 0.1 * (n - this.meanChunk) : n;
    if (!this.aligned) { this.waited++; return; }
    this.player.play(chunk.samples);
  }

  onFaps(msg: FapFrames): void {
    const got = this.decoder.push(msg);
    if (!got) return;
    const nf = this.decoder.nFaps, count = got.values.length / nf, rate = this.faps.sampleRate;
    if (!this.aligned) {
      const last = got.firstFrame + count - 1;
      this.player.samples = Math.round((last + 0.5) * this.faps.framePeriodSamples + this.latency * rate);
      this.aligned = true;
    }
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
