// A/V offset probe: for every rendered video frame, when is it shown (performance-clock ms) and which audio time
// does it depict, against when that audio time is audible (from the AudioContext's output timestamp).
// offset = shown - audible, in ms: positive = the face is late (sound leads; ITU-R BT.1359 "+"), negative = the
// face is early. Fixed-size ring; record() never allocates.

export interface OffsetStats {
  n: number;
  mean: number;
  p50: number;
  p95abs: number;
  maxAbs: number;
}

export class AvProbe {
  private readonly ring: Float64Array;
  private count = 0;
  private next = 0;
  /** Frames rendered with no FAP frame for their time (nothing depicted). */
  blank = 0;
  /** Frames that showed a held frame (jitter buffer underrun). */
  held = 0;

  constructor(readonly capacity = 4096) {
    this.ring = new Float64Array(capacity);
  }

  /** One frame shown at `shownMs` depicting audio that is audible at `audibleMs`. */
  record(shownMs: number, audibleMs: number): void {
    if (!Number.isFinite(shownMs) || !Number.isFinite(audibleMs)) return;
    this.ring[this.next] = shownMs - audibleMs;
    this.next = (this.next + 1) % this.capacity;
    if (this.count < this.capacity) this.count++;
  }

  reset(): void { this.count = 0; this.next = 0; this.blank = 0; this.held = 0; }

  get size(): number { return this.count; }

  /** Offsets (ms), oldest first (allocates; for reports, not the render loop). */
  values(): number[] {
    const out: number[] = [];
    const start = (this.next - this.count + this.capacity) % this.capacity;
    for (let i = 0; i < this.count; i++) out.push(this.ring[(start + i) % this.capacity]);
    return out;
  }

  stats(): OffsetStats {
    const v = this.values();
    if (!v.length) return { n: 0, mean: NaN, p50: NaN, p95abs: NaN, maxAbs: NaN };
    const sorted = [...v].sort((a, b) => a - b);
    const abs = v.map(Math.abs).sort((a, b) => a - b);
    const q = (a: number[], p: number) => a[Math.min(a.length - 1, Math.floor(p * a.length))];
    return { n: v.length, mean: v.reduce((s, x) => s + x, 0) / v.length, p50: q(sorted, 0.5), p95abs: q(abs, 0.95), maxAbs: abs[abs.length - 1] };
  }
}
