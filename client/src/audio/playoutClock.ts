// The audio playout clock: which second of the stream's audio the listener hears now. FAP frames are applied at
// this time (through the jitter buffer), so the lips follow the sound rather than the network.

export interface PlayoutClock {
  /** Stream audio time (s) audible now; may be negative before playout starts. */
  now(): number;
  /** Stream audio time (s) audible at performance time `perfMs` (e.g. when the next video frame is shown). */
  nowAt?(perfMs: number): number;
}

/** Minimal AudioContext surface the clock needs (real AudioContext in the page, a fake in tests). */
export interface AudioTimeSource {
  readonly currentTime: number;
  readonly outputLatency?: number;
  readonly baseLatency?: number;
  getOutputTimestamp?(): { contextTime?: number; performanceTime?: number };
}

/** Seconds from the context's render clock to the loudspeaker (outputLatency, else baseLatency, else 0). */
export function outputLatency(ctx: AudioTimeSource): number {
  return (ctx.outputLatency ?? 0) || (ctx.baseLatency ?? 0);
}

/**
 * Context time of the audio that leaves the loudspeaker at performance time `perfMs` (ms, performance.now()
 * clock). Uses the browser's output timestamp (context time being output at a performance time) when it has
 * one; otherwise currentTime minus the output latency, extrapolated with `perfNowMs`.
 */
export function audibleContextTime(ctx: AudioTimeSource, perfMs: number, perfNowMs: number): number {
  const ts = ctx.getOutputTimestamp?.();
  if (ts && ts.contextTime !== undefined && ts.performanceTime !== undefined && ts.performanceTime > 0) {
    return ts.contextTime + (perfMs - ts.performanceTime) / 1000;
  }
  return ctx.currentTime - outputLatency(ctx) + (perfMs - perfNowMs) / 1000;
}

const perfNow = (): number => (typeof performance !== 'undefined' ? performance.now() : Date.now());

/**
 * Clock for audio scheduled on an AudioContext: stream time 0 was scheduled to play at context time `startAt`.
 * "Now" is what is heard (output timestamp / latency), not what is being rendered.
 */
export class ContextPlayoutClock implements PlayoutClock {
  constructor(private readonly ctx: AudioTimeSource, public startAt: number, private readonly clockMs: () => number = perfNow) {}
  now(): number {
    return this.ctx.currentTime - outputLatency(this.ctx) - this.startAt;
  }
  nowAt(perfMs: number): number {
    return audibleContextTime(this.ctx, perfMs, this.clockMs()) - this.startAt;
  }
  /** Performance time (ms) at which stream time `t` is (or was) audible: the inverse of nowAt. */
  audibleAtMs(t: number): number {
    const perf = this.clockMs();
    return perf + (this.startAt + t - audibleContextTime(this.ctx, perf, perf)) * 1000;
  }
}

/**
 * Clock for live microphone streams with no local playback (the mirror): the face shows the audio captured
 * `delay` seconds ago, where delay ≥ the server's algorithmic latency + network jitter.
 */
export class CaptureClock implements PlayoutClock {
  constructor(private readonly ctx: AudioTimeSource, public startAt: number, public delay: number, private readonly clockMs: () => number = perfNow) {}
  now(): number {
    return this.ctx.currentTime - this.startAt - this.delay;
  }
  nowAt(perfMs: number): number {
    return this.now() + (perfMs - this.clockMs()) / 1000;
  }
}

/** A clock you set by hand (tests, offline rendering). */
export class ManualClock implements PlayoutClock {
  constructor(public time = 0) {}
  now(): number { return this.time; }
  advance(seconds: number): void { this.time += seconds; }
}
