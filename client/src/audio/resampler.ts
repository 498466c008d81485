// Streaming rational resampler (e.g. 48 kHz or 44.1 kHz microphone audio -> the model's 16 kHz): polyphase
// windowed-sinc (Kaiser) low-pass, cutoff a little under the lower Nyquist frequency. Output is independent of
// how the input is chunked. process() allocates nothing (buffers sized at construction for maxChunk).

function gcd(a: number, b: number): number { while (b) { [a, b] = [b, a % b]; } return a; }

function besselI0(x: number): number {
  let sum = 1, term = 1;
  for (let k = 1; k < 50; k++) { term *= (x / (2 * k)) ** 2; sum += term; if (term < 1e-12 * sum) break; }
  return sum;
}

export interface ResamplerOptions {
  /** Largest input chunk passed to process(). */
  maxChunk?: number;
  /** Filter half-length in input-rate zero crossings of the lower rate (quality vs cost). */
  halfTaps?: number;
  /** Cutoff as a fraction of the lower Nyquist frequency. */
  cutoff?: number;
  /** Kaiser window beta (stop-band attenuation ~ 8.7·beta dB for large beta). */
  beta?: number;
}

export class Resampler {
  readonly up: number;
  readonly down: number;
  readonly taps: number;
  private readonly table: Float32Array; // [phase][tap]
  private readonly buf: Float32Array;
  private fill: number; // samples in buf (history + new)
  private pos: number; // next output position, in units of 1/up input samples, relative to buf[0]
  readonly maxChunk: number;

  constructor(readonly inRate: number, readonly outRate: number, opts: ResamplerOptions = {}) {
    if (!(inRate > 0 && outRate > 0 && Number.isInteger(inRate) && Number.isInteger(outRate))) {
      throw new Error(`sample rates must be positive integers, got ${inRate} -> ${outRate}`);
    }
    const g = gcd(inRate, outRate);
    this.up = outRate / g;
    this.down = inRate / g;
    this.maxChunk = opts.maxChunk ?? 8192;
    const ratio = Math.min(1, outRate / inRate); // cutoff relative to the input Nyquist
    const cutoff = (opts.cutoff ?? 0.9) * ratio;
    const half = Math.ceil((opts.halfTaps ?? 16) / ratio);
    this.taps = 2 * half;
    const beta = opts.beta ?? 8.6;
    const L = this.up;
    this.table = new Float32Array(L * this.taps);
    const i0b = besselI0(beta);
    for (let p = 0; p < L; p++) {
      // phase p: output sits p/L input samples after input index i; taps k cover x[i - half + 1 + k]
      let sum = 0;
      for (let k = 0; k < this.taps; k++) {
        const x = k - half + 1 - p / L; // distance (input samples) from the output point
        const s = x === 0 ? 1 : Math.sin(Math.PI * cutoff * x) / (Math.PI * cutoff * x);
        const r = x / (half + 1);
        const w = Math.abs(r) >= 1 ? 0 : besselI0(beta * Math.sqrt(1 - r * r)) / i0b;
        const h = cutoff * s * w;
        this.table[p * this.taps + k] = h;
        sum += h;
      }
      for (let k = 0; k < this.taps; k++) this.table[p * this.taps + k] /= sum; // unity DC gain per phase
    }
    this.buf = new Float32Array(this.taps + this.maxChunk);
    this.fill = this.taps - 1; // zero history
    this.pos = (this.taps - 1) * L; // output 0 depicts input sample 0 (which sits after taps-1 zeros of history)
  }

  /** Largest number of outputs one process() call of n inputs can produce. */
  maxOutput(n: number): number {
    return Math.ceil((n * this.up) / this.down) + 1;
  }

  /** Resample `input` (n samples) into `out`; returns the number of output samples written. */
  process(input: ArrayLike<number>, out: Float32Array, n = input.length): number {
    if (n > this.maxChunk) throw new Error(`chunk of ${n} samples exceeds maxChunk ${this.maxChunk}`);
    const buf = this.buf, L = this.up, M = this.down, T = this.taps, table = this.table;
    for (let i = 0; i < n; i++) buf[this.fill + i] = input[i];
    this.fill += n;
    let written = 0;
    // output at position pos needs input indices floor(pos/L) - half + 1 ... + T - 1 (relative to the tap origin)
    for (;;) {
      const i = Math.floor(this.pos / L);
      const start = i - T / 2 + 1;
      if (start + T > this.fill) break;
      if (written >= out.length) throw new Error(`output buffer of ${out.length} samples is too small`);
      const p = this.pos - i * L;
      let acc = 0;
      const o = p * T;
      for (let k = 0; k < T; k++) acc += table[o + k] * buf[start + k];
      out[written++] = acc;
      this.pos += M;
    }
    // keep what future outputs need: from the next output's first tap on
    const keepFrom = Math.max(0, Math.min(this.fill, Math.floor(this.pos / L) - T / 2 + 1));
    buf.copyWithin(0, keepFrom, this.fill);
    this.fill -= keepFrom;
    this.pos -= keepFrom * L;
    return written;
  }
}
