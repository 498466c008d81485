// The sending half of a live stream (used by /ws/synthesize and /ws/classroom): audio at the capture rate in,
// resampled to the model's rate, PCM16 or Opus (one WebCodecs packet per 20 ms), numbered AudioChunks out through
// `send`. Audio pushed before the server's Ready is kept (bounded) and sent once the rate is known; while
// disconnected it is dropped.
import { OpusUplinkEncoder, type OpusApplication } from '../audio/opusCodec';
import { floatToPcm16 } from '../audio/pcm';
import { Resampler } from '../audio/resampler';
import { audioMessage, encodeClientMessage, SampleEncoding } from './codec';

export interface OpusUplinkOptions { bitrate?: number; application?: OpusApplication }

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
  private opusEncoder: OpusUplinkEncoder | null = null;
  /** Errors of the Opus encoder (the page shows them). */
  onError: (message: string) => void = () => {};

  /** `opus`: send Opus packets (Hello.encoding OPUS) instead of PCM16; undefined = PCM16. */
  constructor(readonly inputRate: number, private readonly send: (data: Uint8Array) => boolean, readonly maxPendingSeconds = 5,
    readonly opus?: OpusUplinkOptions) {
    if (!(inputRate > 0)) throw new Error(`inputRate must be > 0, got ${inputRate}`);
  }

  get encoding(): SampleEncoding { return this.opus ? SampleEncoding.OPUS : SampleEncoding.PCM16LE; }

  /** Samples (model rate) by which the decoded audio lags what was captured: the Opus encoder's look-ahead. */
  get delaySamples(): number { return this.opusEncoder?.delaySamples ?? 0; }

  get isReady(): boolean { return this.ready; }
  get modelRate(): number { return this.resampler?.outRate ?? 0; }

  /** A new connection: sequence numbers restart at 0; audio waits for configure(). */
  reset(): void {
    this.ready = false;
    this.sequence = 0;
    this.opusEncoder?.reset();
  }

  /** Not connected: drop what waits. */
  disconnect(): void {
    this.ready = false;
    this.pending = []; this.pendingSamples = 0;
    this.opusEncoder?.reset();
  }

  /** Ready arrived: the model's rate and the largest chunk it accepts; then the audio kept so far is sent. */
  configure(modelRate: number, maxChunkSamples: number): void {
    const chunk = Math.max(128, Math.min(4096, Math.floor((maxChunkSamples * this.inputRate) / modelRate) - 16));
    if (!this.resampler || this.resampler.outRate !== modelRate || this.resampler.maxChunk !== chunk) {
      this.resampler = new Resampler(this.inputRate, modelRate, { maxChunk: chunk });
      this.resampled = new Float32Array(this.resampler.maxOutput(chunk));
      this.pcm = new Uint8Array(2 * this.resampled.length);
    }
    if (this.opus && (!this.opusEncoder || this.opusEncoder.rate !== modelRate)) {
      this.opusEncoder = new OpusUplinkEncoder(modelRate, this.opus.bitrate ?? 24000, this.opus.application ?? 'lowdelay',
        (packet, samples) => this.sendPacket(packet, samples), (m) => this.onError(m));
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
    if (this.opusEncoder) { this.opusEncoder.push(this.resampled, n); return; }
    const bytes = floatToPcm16(this.resampled, this.pcm, n);
    const data = encodeClientMessage(audioMessage(this.sequence++, this.pcm.subarray(0, bytes)));
    if (this.send(data)) { this.bytesOut += data.length; this.sentSamples += n; }
  }

  /** One Opus packet from the encoder (asynchronous, in order): a numbered AudioChunk. */
  private sendPacket(packet: Uint8Array, samples: number): void {
    if (!this.ready) return;
    const data = encodeClientMessage(audioMessage(this.sequence++, packet));
    if (this.send(data)) { this.bytesOut += data.length; this.sentSamples += samples; }
  }
}
