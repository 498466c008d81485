// Core of the capture worklet, kept pure for tests: collects 128-frame render quanta into fixed-size blocks
// drawn from a pool of preallocated buffers; a full block is handed out (transferred to the main thread, which
// returns it to the pool after use). No allocation: when the pool is empty, audio is dropped and counted.

export class BlockPacker {
  private readonly pool: Float32Array[] = [];
  private current: Float32Array | null = null;
  private fill = 0;
  /** Samples dropped because no buffer was free. */
  dropped = 0;
  /** Stream sample index of the first sample of the current block. */
  private blockStart = 0;
  private total = 0;

  constructor(readonly blockSize: number, poolSize: number) {
    if (!(blockSize >= 128 && poolSize >= 2)) throw new Error(`blockSize ${blockSize} / poolSize ${poolSize} too small`);
    for (let i = 0; i < poolSize; i++) this.pool.push(new Float32Array(blockSize));
  }

  /** Return a buffer (after the consumer is done with it). */
  recycle(buf: Float32Array): void {
    if (buf.length === this.blockSize && this.pool.length < 64) this.pool.push(buf);
  }

  get free(): number { return this.pool.length; }

  /**
   * Append samples; calls emit(block, startSample) for each completed block (ownership passes to the callee).
   */
  push(samples: Float32Array, emit: (block: Float32Array, startSample: number) => void): void {
    let i = 0;
    const n = samples.length;
    while (i < n) {
      if (this.current === null) {
        const next = this.pool.pop();
        if (next === undefined) { this.dropped += n - i; this.total += n - i; return; }
        this.current = next; this.fill = 0; this.blockStart = this.total;
      }
      const take = Math.min(n - i, this.blockSize - this.fill);
      this.current.set(samples.subarray(i, i + take), this.fill);
      this.fill += take; i += take; this.total += take;
      if (this.fill === this.blockSize) {
        const block = this.current;
        this.current = null;
        emit(block, this.blockStart);
      }
    }
  }
}
