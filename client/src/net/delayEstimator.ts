// Adaptive playout delay: the server's algorithmic latency is the floor, the network and the receiving page add
// the rest. Each FAP frame reports the delay at which it would have arrived just in time (the current delay minus
// its headroom at arrival); the delay follows the largest such value of the last `windowSeconds` plus a safety
// margin — up at once (a late frame is a visible stall), down slowly (at most `decayPerSecond` s per second).
// Fixed-size ring; observe() never allocates.

export interface DelayOptions {
  /** Lowest delay (s): the algorithmic latency. */
  floor: number;
  /** Added above the largest required delay seen (s). */
  margin?: number;
  windowSeconds?: number;
  decayPerSecond?: number;
  /** Never above this (s). */
  ceiling?: number;
}

export class DelayEstimator {
  readonly floor: number;
  readonly margin: number;
  readonly windowSeconds: number;
  readonly decayPerSecond: number;
  readonly ceiling: number;
  private readonly times = new Float64Array(64);
  private readonly maxima = new Float64Array(64); // per-bucket max of required delay
  private current: number;
  private lastUpdate = NaN;

  constructor(opts: DelayOptions) {
    if (!(opts.floor >= 0)) throw new Error(`floor must be >= 0 s, got ${opts.floor}`);
    this.floor = opts.floor;
    this.margin = opts.margin ?? 0.03;
    this.windowSeconds = opts.windowSeconds ?? 4;
    this.decayPerSecond = opts.decayPerSecond ?? 0.05;
    this.ceiling = opts.ceiling ?? 1.5;
    this.current = Math.min(this.ceiling, this.floor + this.margin);
    this.times.fill(-Infinity);
  }

  get delay(): number { return this.current; }

  /** A frame that needed `required` seconds of delay to be on time, observed at time `now` (s). */
  observe(required: number, now: number): number {
    if (Number.isFinite(required)) {
      const bucketSec = this.windowSeconds / this.times.length;
      const b = Math.floor(now / bucketSec), slot = ((b % this.times.length) + this.times.length) % this.times.length;
      if (this.times[slot] !== b) { this.times[slot] = b; this.maxima[slot] = -Infinity; }
      if (required > this.maxima[slot]) this.maxima[slot] = required;
    }
    return this.update(now);
  }

  /** Recompute the delay for time `now` (s). */
  update(now: number): number {
    const bucketSec = this.windowSeconds / this.times.length;
    const newest = Math.floor(now / bucketSec);
    let worst = -Infinity;
    for (let i = 0; i < this.times.length; i++) {
      if (this.times[i] > newest - this.times.length && this.times[i] <= newest) worst = Math.max(worst, this.maxima[i]);
    }
    const target = Math.min(this.ceiling, Math.max(this.floor + this.margin, worst + this.margin));
    const dt = Number.isFinite(this.lastUpdate) ? Math.max(0, now - this.lastUpdate) : 0;
    this.lastUpdate = now;
    if (target >= this.current) this.current = target;
    else this.current = Math.max(target, this.current - this.decayPerSecond * dt);
    return this.current;
  }
}
