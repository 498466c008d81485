// Plays one relayed audio stream (another participant's PCM16 chunks) on the page's AudioContext through a
// PlayoutScheduler, and is that stream's playout clock: which of its audio times is audible at a given moment.
import { pcm16ToFloat } from './pcm';
import { LevelTrack } from './levelTrack';
import { PlayoutScheduler } from './playoutScheduler';
import { audibleContextTime, type PlayoutClock } from './playoutClock';

export class StreamPlayer implements PlayoutClock {
  readonly scheduler: PlayoutScheduler;
  readonly levels: LevelTrack;
  /** Stream samples received so far (the timeline position of the next chunk). */
  samples = 0;
  chunks = 0;
  private readonly gain: GainNode;
  /** Called with the new audible stream time when a re-anchor moved the clock back (frames must be accepted again). */
  onRewind: ((t: number) => void) | null = null;

  constructor(readonly ctx: AudioContext, readonly rate: number, delay: number) {
    this.scheduler = new PlayoutScheduler(delay);
    this.levels = new LevelTrack(rate, 0.01, 30);
    this.gain = ctx.createGain();
    this.gain.connect(ctx.destination);
  }

  set volume(v: number) { this.gain.gain.value = v; }

  /** One PCM16LE chunk: scheduled at its place on the stream's timeline. */
  play(pcm: Uint8Array): void {
    const n = pcm.length >>> 1;
    if (n === 0) return;
    const buf = this.ctx.createBuffer(1, n, this.rate);
    const data = buf.getChannelData(0);
    pcm16ToFloat(pcm, data);
    this.scheduleBuffer(buf, n, data);
  }

  /** Decoded audio (an Opus packet) at `rate`, placed as if scheduled when its packet arrived (`arrived`, context
   * time): the decoder's own latency must not move the anchor, or every slow decode would re-anchor the voice. */
  playFloat(samples: Float32Array, rate: number, arrived?: number): void {
    if (samples.length === 0) return;
    const buf = this.ctx.createBuffer(1, samples.length, rate);
    buf.copyToChannel(samples as Float32Array<ArrayBuffer>, 0);
    const n = Math.round((samples.length * this.rate) / rate);
    if (rate === this.rate) this.scheduleBuffer(buf, n, samples, arrived);
    else { // levels are kept at the stream's rate: every k-th sample is enough for a 10 ms RMS
      const k = rate / this.rate, lv = new Float32Array(n);
      for (let i = 0; i < n; i++) lv[i] = samples[Math.min(samples.length - 1, Math.floor(i * k))];
      this.scheduleBuffer(buf, n, lv, arrived);
    }
  }

  private scheduleBuffer(buf: AudioBuffer, n: number, data: Float32Array, arrived?: number): void {
    const heardBefore = this.now();
    const now = arrived === undefined ? this.ctx.currentTime : Math.min(arrived, this.ctx.currentTime);
    const at = this.scheduler.schedule(this.samples / this.rate, now, n / this.rate);
    const heard = this.now();
    if (heard < heardBefore) this.onRewind?.(heard); // after a silence with no audio at all (mute)
    const src = this.ctx.createBufferSource();
    src.buffer = buf;
    src.connect(this.gain);
    src.start(at);
    this.samples += n;
    this.chunks++;
    this.levels.push(data);
  }

  /** Audio that was lost (dropped by a queue): advance the timeline by n samples. */
  skip(n: number): void {
    this.samples += n;
    this.levels.skip(n);
  }

  setDelay(d: number): void { this.scheduler.setDelay(d); }

  now(): number { return this.nowAt(performance.now()); }

  nowAt(perfMs: number): number {
    return this.scheduler.streamTime(audibleContextTime(this.ctx, perfMs, performance.now()));
  }

  /** Performance time (ms) at which stream time t is audible. */
  audibleAtMs(t: number): number {
    const perf = performance.now();
    return perf + (this.scheduler.anchor + t - audibleContextTime(this.ctx, perf, perf)) * 1000;
  }

  close(): void { this.gain.disconnect(); }
}
