// Loudness of a stream over its audio time: RMS per fixed bin (default 10 ms) in a ring, so a page can ask
// "was there speech at stream time t?" (the speaking indicator, and the browser tests' speech/silence labels).
// Fixed capacity; push() and levelAt() never allocate.

export class LevelTrack {
  readonly binSamples: number;
  private readonly sumSq: Float64Array;
  private readonly counts: Uint32Array;
  private total = 0; // samples pushed so far (stream sample index of the next sample)

  constructor(readonly sampleRate: number, readonly binSeconds = 0.01, readonly capacitySeconds = 30) {
    if (!(sampleRate > 0)) throw new Error(`sampleRate must be > 0, got ${sampleRate}`);
    if (!(binSeconds > 0 && capacitySeconds >= binSeconds)) throw new Error(`bad bin ${binSeconds} s / capacity ${capacitySeconds} s`);
    this.binSamples = Math.max(1, Math.round(sampleRate * binSeconds));
    const bins = Math.ceil(capacitySeconds / binSeconds);
    this.sumSq = new Float64Array(bins);
    this.counts = new Uint32Array(bins);
  }

  /** Stream time (s) of the next sample. */
  get end(): number { return this.total / this.sampleRate; }

  /** Skip `n` samples of stream time (audio not heard, e.g. muted); they read as silence. */
  skip(n: number): void {
    if (n >= this.sumSq.length * this.binSamples) { // longer than the ring (e.g. a late joiner's start): O(1)
      this.sumSq.fill(0); this.counts.fill(0); this.total += n;
      return;
    }
    for (let i = 0; i < n; i++) this.add(0);
  }

  push(samples: ArrayLike<number>, n = samples.length): void {
    for (let i = 0; i < n; i++) this.add(samples[i]);
  }

  private add(x: number): void {
    const bin = Math.floor(this.total / this.binSamples);
    const slot = bin % this.sumSq.length;
    if (this.total % this.binSamples === 0) { this.sumSq[slot] = 0; this.counts[slot] = 0; }
    this.sumSq[slot] += x * x;
    this.counts[slot]++;
    this.total++;
  }

  /** RMS level in dBFS of the bin holding stream time t (-Infinity outside the kept range or before any audio). */
  levelAt(t: number): number {
    const bin = Math.floor((t * this.sampleRate) / this.binSamples);
    const newest = Math.floor((this.total - 1) / this.binSamples);
    if (!(bin >= 0) || bin > newest || bin <= newest - this.sumSq.length) return -Infinity;
    const slot = bin % this.sumSq.length;
    const c = this.counts[slot];
    if (c === 0) return -Infinity;
    const rms = Math.sqrt(this.sumSq[slot] / c);
    return rms > 0 ? 20 * Math.log10(rms) : -Infinity;
  }

  /** Highest bin level (dBFS) within [t0, t1]. */
  maxLevel(t0: number, t1: number): number {
    let best = -Infinity;
    const step = this.binSamples / this.sampleRate;
    for (let t = t0; t <= t1 + 1e-9; t += step) best = Math.max(best, this.levelAt(t));
    return best;
  }
}
