// The audio playout clock: which second of the stream's audio the listener hears now. FAP frames are applied at
// this time (through the jitter buffer), so the lips follow the sound rather than the network.

export interface PlayoutClock {
  /** Stream audio time (s) audible now; may be negative before playout starts. */
  now(): number;
}

/** Minimal AudioContext surface the clock needs (real AudioContext in the page, a fake in tests). */
export interface AudioTimeSource {
  readonly currentTime: number;
  readonly outputLatency?: number;
  readonly baseLatency?: number;
}

/**
 * Clock for audio scheduled on an AudioContext: stream time 0 was scheduled to play at context time `startAt`.
 * The output latency (time from the context clock to the loudspeaker) is subtracted so that "now" is what is
 * heard, not what is being rendered.
 */
export class ContextPlayoutClock implements PlayoutClock {
  constructor(private readonly ctx: AudioTimeSource, public startAt: number) {}
  now(): number {
    const latency = (this.ctx.outputLatency ?? 0) || (this.ctx.baseLatency ?? 0);
    return this.ctx.currentTime - latency - this.startAt;
  }
}

/**
 * Clock for live microphone streams with no local playback (the mirror): the face shows the audio captured
 * `delay` seconds ago, where delay ≥ the server's algorithmic latency + network jitter.
 */
export class CaptureClock implements PlayoutClock {
  constructor(private readonly ctx: AudioTimeSource, public startAt: number, public delay: number) {}
  now(): number {
    return this.ctx.currentTime - this.startAt - this.delay;
  }
}

/** A clock you set by hand (tests, offline rendering). */
export class ManualClock implements PlayoutClock {
  constructor(public time = 0) {}
  now(): number { return this.time; }
  advance(seconds: number): void { this.time += seconds; }
}
