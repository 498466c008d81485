// The sending half of a live stream (used by /ws/synthesize and /ws/classroom): audio at the capture rate in,
// resampled to the model's rate, PCM16, numbered AudioChunks out through `send`. Audio pushed before the
// server's Ready is kept (bounded) and sent once the rate is known; while disconnected it is dropped.
import { floatToPcm16 } from '../audio/pcm';
import { Resampler } from '../audio/resampler';
import { audioMessage, encodeClientMessage } from './codec';

export class AudioUplink {
  /** Samples sent at the model rate over the whole client timeline (all connections). */
  sentSamples = 0;
  bytesOut = 0;
  private sequence = 0;
  private ready = false;
  private resampler: Resampler | null = null;
  private resampled = new Float32Array(0);
  private pcm = new Uint8Array(0);
  private pending: Float32Array[] = [];
  private pendingSamples = 0;

  constructor(readonly inputRate: number, private readonly send: (data: Uint8Array) => boolean, readonly maxPendingSeconds = 5) {
    if (!(inputRate > 0)) throw new Error(`inputRate must be > 0, got ${inputRate}`);
  }

  get isReady(): boolean { return this.ready; }
  get modelRate(): number { return this.resampler?.outRate ?? 0; }

  /** A new connection: sequence numbers restart at 0; audio waits for configure(). */
  reset(): void {
    this.ready = false;
    this.sequence = 0;
  }

  /** Not connected: drop what waits. */
  disconnect(): void {
    this.ready = false;
    this.pending = []; this.pendingSamples = 0;
  }

  /** Ready arrived: the model's rate and the largest chunk it accepts; then the audio kept so far is sent. */
  configure(modelRate: number, maxChunkSamples: number): void {
    const chunk = Math.max(128, Math.min(4096, Math.floor((maxChunkSamples * this.inputRate) / modelRate) - 16));
    if (!this.resampler || this.resampler.outRate !== modelRate || this.resampler.maxChunk !== chunk) {
      this.resampler = new Resampler(this.inputRate, modelRate, { maxChunk: chunk });
      this.resampled = new Float32Array(this.resampler.maxOutput(chunk));
      this.pcm = new Uint8Array(2 * this.resampled.length);
    }
    this.ready = true;
    const pending = this.pending;
    this.pending = []; this.pendingSamples = 0;
    for (const p of pending) this.push(p);
  }

  /** Audio at inputRate. */
  push(samples: Float32Array): void {
    if (!this.ready || !this.resampler) {
      if (this.pendingSamples + samples.length <= this.maxPendingSeconds * this.inputRate) {
        this.pending.push(samples.slice()); this.pendingSamples += samples.length;
      }
      return;
    }
    const max = this.resampler.maxChunk;
    for (let i = 0; i < samples.length; i += max) this.sendChunk(samples.subarray(i, Math.min(samples.length, i + max)));
  }

  private sendChunk(chunk: Float32Array): void {
    const n = this.resampler!.process(chunk, this.resampled);
    if (n === 0) return;
    const bytes = floatToPcm16(this.resampled, this.pcm, n);
    const data = encodeClientMessage(audioMessage(this.sequence++, this.pcm.subarray(0, bytes)));
    if (this.send(data)) { this.bytesOut += data.length; this.sentSamples += n; }
  }
}
