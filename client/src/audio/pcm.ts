// PCM16 little-endian <-> float conversion (the wire's audio encoding). Allocation-free forms write into
// caller-provided buffers.

/** float [-1, 1] -> int16 LE bytes into `out` (2·n bytes), rounding, clipping to [-32768, 32767]. Returns bytes written. */
export function floatToPcm16(input: ArrayLike<number>, out: Uint8Array, n = input.length): number {
  if (out.length < 2 * n) throw new Error(`PCM16 output holds ${out.length} bytes, need ${2 * n}`);
  for (let i = 0; i < n; i++) {
    let s = Math.round(input[i] * 32768);
    if (!(s > -32768)) s = -32768; // also maps NaN to -32768? no: NaN handled below
    if (Number.isNaN(input[i])) s = 0;
    if (s > 32767) s = 32767;
    const u = s < 0 ? s + 65536 : s;
    out[2 * i] = u & 0xff;
    out[2 * i + 1] = u >>> 8;
  }
  return 2 * n;
}

/** int16 LE bytes -> Int16Array (copy, platform-endianness independent). */
export function unpackPcm16(bytes: Uint8Array): Int16Array {
  if (bytes.length % 2) throw new Error(`PCM16 audio has an odd byte length ${bytes.length}`);
  const out = new Int16Array(bytes.length / 2);
  for (let i = 0; i < out.length; i++) {
    const u = bytes[2 * i] | (bytes[2 * i + 1] << 8);
    out[i] = u >= 32768 ? u - 65536 : u;
  }
  return out;
}

/** int16 LE bytes -> float32 in [-1, 1) into `out`; returns samples written. */
export function pcm16ToFloat(bytes: Uint8Array, out: Float32Array): number {
  const n = bytes.length >>> 1;
  if (out.length < n) throw new Error(`float output holds ${out.length} samples, need ${n}`);
  for (let i = 0; i < n; i++) {
    const u = bytes[2 * i] | (bytes[2 * i + 1] << 8);
    out[i] = (u >= 32768 ? u - 65536 : u) / 32768;
  }
  return n;
}
