// Jitter buffer for FAP frames keyed by their audio timestamp (seconds of stream audio). Frames may arrive late,
// reordered or with gaps; sample(t) gives the face for audio time t: linear interpolation between the frames
// around t, the last frame held over a gap (for up to holdSeconds), then an eased return to neutral.
// Fixed capacity, preallocated: push and sample never allocate.

export type SampleState = 'empty' | 'interpolated' | 'held' | 'neutral';

export interface JitterStats {
  received: number;
  /** Frames that arrived after their time had already been shown (dropped). */
  late: number;
  /** Frames dropped because the buffer was full (oldest first). */
  overflow: number;
  /** Frames that replaced a frame with the same timestamp. */
  duplicates: number;
  /** sample() calls that found no frame at or after t (a gap or an underrun). */
  underruns: number;
}

export interface JitterBufferOptions {
  nFaps: number;
  capacity?: number;
  /** How long the last frame is held over a gap before easing back to neutral. */
  holdSeconds?: number;
  /** Duration of the ease back to neutral. */
  releaseSeconds?: number;
}

export class JitterBuffer {
  readonly nFaps: number;
  readonly capacity: number;
  readonly holdSeconds: number;
  readonly releaseSeconds: number;
  readonly stats: JitterStats = { received: 0, late: 0, overflow: 0, duplicates: 0, underruns: 0 };
  private readonly times: Float64Array;
  private readonly values: Float32Array;
  private head = 0; // index of the oldest frame in the ring
  private count = 0;
  /** Frames with time < this have been passed by playout; arrivals before it are late. */
  private shownUntil = -Infinity;
  private readonly last: Float32Array; // last frame shown before a gap
  private lastTime = -Infinity;

  constructor(opts: JitterBufferOptions) {
    if (!(opts.nFaps >= 1)) throw new Error(`nFaps must be >= 1, got ${opts.nFaps}`);
    this.nFaps = opts.nFaps;
    this.capacity = opts.capacity ?? 256;
    if (!(this.capacity >= 2)) throw new Error(`capacity must be >= 2, got ${this.capacity}`);
    this.holdSeconds = opts.holdSeconds ?? 0.25;
    this.releaseSeconds = opts.releaseSeconds ?? 0.15;
    this.times = new Float64Array(this.capacity);
    this.values = new Float32Array(this.capacity * this.nFaps);
    this.last = new Float32Array(this.nFaps);
  }

  get size(): number { return this.count; }

  /** Audio time of the last frame shown (interpolated or held), -Infinity before the first. */
  get shownTime(): number { return this.lastTime; }

  /** Timestamp of the newest buffered frame (or -Infinity). */
  get newestTime(): number {
    return this.count ? this.times[(this.head + this.count - 1) % this.capacity] : -Infinity;
  }

  /** The playout clock jumped back to audio time t: frames at or after t are accepted again. */
  rewind(t: number): void {
    if (t < this.shownUntil) this.shownUntil = t;
    if (t < this.lastTime) this.lastTime = t;
  }

  reset(): void {
    this.head = 0; this.count = 0; this.shownUntil = -Infinity; this.lastTime = -Infinity; this.last.fill(0);
  }

  /** Insert frame values[offset .. offset+nFaps) at audio time `time`. Returns false when dropped as late. */
  push(time: number, values: ArrayLike<number>, offset = 0): boolean {
    this.stats.received++;
    if (!Number.isFinite(time)) throw new Error(`frame time ${time} is not finite`);
    if (time < this.shownUntil) { this.stats.late++; return false; }
    const cap = this.capacity, n = this.nFaps;
    // find insertion point from the newest end (frames mostly arrive in order)
    let pos = this.count;
    while (pos > 0 && this.times[(this.head + pos - 1) % cap] > time) pos--;
    if (pos > 0 && this.times[(this.head + pos - 1) % cap] === time) {
      const slot = (this.head + pos - 1) % cap;
      for (let f = 0; f < n; f++) this.values[slot * n + f] = values[offset + f];
      this.stats.duplicates++;
      return true;
    }
    if (this.count === cap) {
      if (pos === 0) { this.stats.overflow++; return false; } // older than everything in a full buffer
      this.head = (this.head + 1) % cap; this.count--; pos--; this.stats.overflow++;
    }
    // shift newer frames one slot towards the tail
    for (let k = this.count; k > pos; k--) {
      const dst = (this.head + k) % cap, src = (this.head + k - 1) % cap;
      this.times[dst] = this.times[src];
      for (let f = 0; f < n; f++) this.values[dst * n + f] = this.values[src * n + f];
    }
    const slot = (this.head + pos) % cap;
    this.times[slot] = time;
    for (let f = 0; f < n; f++) this.values[slot * n + f] = values[offset + f];
    this.count++;
    return true;
  }

  /** Write the face for audio time t into out (nFaps values); frames no longer needed are released. */
  sample(t: number, out: Float32Array): SampleState {
    const cap = this.capacity, n = this.nFaps;
    // release frames that are entirely in the past: keep the newest frame with time <= t as the left neighbour
    while (this.count >= 2 && this.times[(this.head + 1) % cap] <= t) {
      this.head = (this.head + 1) % cap; this.count--;
    }
    if (t > this.shownUntil) this.shownUntil = t;
    if (this.count === 0) return this.afterGap(t, out);
    const a = this.head, ta = this.times[a];
    if (t < ta) { // before the first frame: nothing to show yet for t
      if (this.lastTime === -Infinity) { out.fill(0); return 'empty'; }
      return this.afterGap(t, out);
    }
    if (this.count >= 2) {
      const b = (this.head + 1) % cap, tb = this.times[b];
      const w = (t - ta) / (tb - ta);
      for (let f = 0; f < n; f++) out[f] = this.values[a * n + f] + w * (this.values[b * n + f] - this.values[a * n + f]);
      this.remember(out, t);
      return 'interpolated';
    }
    // only the left neighbour exists: t is past the newest frame
    if (t === ta) {
      for (let f = 0; f < n; f++) out[f] = this.values[a * n + f];
      this.remember(out, t);
      return 'interpolated';
    }
    for (let f = 0; f < n; f++) this.last[f] = this.values[a * n + f];
    this.lastTime = ta;
    return this.afterGap(t, out);
  }

  private remember(out: Float32Array, t: number): void {
    this.last.set(out);
    this.lastTime = t;
  }

  private afterGap(t: number, out: Float32Array): SampleState {
    this.stats.underruns++;
    const since = t - this.lastTime;
    if (this.lastTime === -Infinity) { out.fill(0); return 'empty'; }
    if (since <= this.holdSeconds) { out.set(this.last); return 'held'; }
    const r = Math.min(1, (since - this.holdSeconds) / this.releaseSeconds);
    if (r >= 1) { out.fill(0); return 'neutral'; }
    const k = 1 - r * r * (3 - 2 * r);
    for (let f = 0; f < this.nFaps; f++) out[f] = k * this.last[f];
    return 'held';
  }
}
