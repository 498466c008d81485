// One live synthesis stream over WebSocket /ws/synthesize: Hello -> Ready, audio chunks out (resampled to the
// model's rate, PCM16), FAP frames in -> decoded -> jitter buffer keyed by audio time. Survives reconnects: each
// connection is a new server stream, mapped onto the client's continuous audio timeline by its start sample.
import { floatToPcm16 } from '../audio/pcm';
import { Resampler } from '../audio/resampler';
import {
  audioMessage, decodeServerMessage, encodeClientMessage, endMessage, FapDecoder, helloMessage, WireError,
  type FapStream,
} from './codec';
import { JitterBuffer } from './jitterBuffer';
import { ReconnectingSocket, type SocketLike, type SocketState, type Timers } from './reconnectingSocket';

export interface SynthClientOptions {
  url: string;
  /** Rate of the audio handed to pushAudio(). */
  inputRate: number;
  modelId?: string;
  fapRate?: number;
  /** Extra playout delay beyond the server's algorithmic latency (network jitter), seconds. */
  jitterMargin?: number;
  factory?: (url: string) => SocketLike;
  timers?: Timers;
  onState?: (state: SocketState | 'ready' | 'ended') => void;
  onReady?: (info: { modelId: string; modelName: string; fapIds: number[]; playoutDelay: number; sampleRate: number }) => void;
  onError?: (message: string, code?: number) => void;
}

export class SynthClient {
  readonly socket: ReconnectingSocket;
  jitter: JitterBuffer | null = null;
  fapIds: number[] = [];
  /** Seconds the audio playout must lag the capture so that FAP frames are there in time. */
  playoutDelay = 0.2;
  bytesIn = 0;
  bytesOut = 0;
  framesReceived = 0;
  /** Headroom (s) of the latest frame at arrival: its audio time minus the playout time then (negative = late). */
  lastHeadroom = NaN;
  playoutTimeAt: () => number = () => 0;
  private decoder: FapDecoder | null = null;
  private resampler: Resampler | null = null;
  private resampled = new Float32Array(0);
  private pcm = new Uint8Array(0);
  private sequence = 0;
  private ready = false;
  private sentSamples = 0; // at the model rate, over the whole client timeline
  private streamStart = 0; // client timeline sample at which the current server stream began
  private modelRate = 16000;
  private pending: Float32Array[] = []; // audio before Ready (bounded)
  private pendingSamples = 0;

  constructor(private readonly opts: SynthClientOptions) {
    this.socket = new ReconnectingSocket({
      url: opts.url,
      factory: opts.factory ?? ((u) => new WebSocket(u) as unknown as SocketLike),
      timers: opts.timers ?? { setTimeout: (f, ms) => setTimeout(f, ms), clearTimeout: (h) => clearTimeout(h as number) },
      onOpen: () => this.onOpen(),
      onMessage: (d) => this.onMessage(d),
      onState: (s) => opts.onState?.(s),
      onClose: (code, reason, retry) => {
        this.ready = false;
        if (code >= 4000) opts.onError?.(`server closed the stream (${code}${reason ? `: ${reason}` : ''})${retry ? '; reconnecting' : ''}`, code);
      },
    });
  }

  start(): void { this.socket.start(); }

  /** No more audio: ask the server for the last frames. */
  end(): void {
    if (this.ready) this.socket.send(encodeClientMessage(endMessage()));
  }

  stop(): void { this.socket.stop(); this.ready = false; }

  /** Audio time (s, client timeline) of frame `frame` of the current server stream. */
  private frameTime(frameSample: number, rate: number): number {
    return (this.streamStart + frameSample) / rate;
  }

  /** Microphone/file audio at inputRate; resampled and sent when connected (dropped while disconnected). */
  pushAudio(samples: Float32Array): void {
    if (!this.ready || !this.resampler) {
      if (this.pendingSamples + samples.length <= 5 * this.opts.inputRate) { this.pending.push(samples.slice()); this.pendingSamples += samples.length; }
      return;
    }
    const max = this.resampler.maxChunk;
    for (let i = 0; i < samples.length; i += max) this.sendResampled(samples.subarray(i, Math.min(samples.length, i + max)));
  }

  private sendResampled(chunk: Float32Array): void {
    const r = this.resampler!;
    const n = r.process(chunk, this.resampled);
    if (n === 0) return;
    const bytes = floatToPcm16(this.resampled, this.pcm, n);
    const data = encodeClientMessage(audioMessage(this.sequence++, this.pcm.subarray(0, bytes)));
    if (this.socket.send(data)) { this.bytesOut += data.length; this.sentSamples += n; }
  }

  private onOpen(): void {
    this.ready = false;
    this.sequence = 0;
    this.streamStart = this.sentSamples;
    const data = encodeClientMessage(helloMessage({ modelId: this.opts.modelId, sampleRate: 0, fapRate: this.opts.fapRate ?? 25 }));
    this.socket.send(data);
    this.bytesOut += data.length;
  }

  private onMessage(raw: unknown): void {
    const data = raw instanceof ArrayBuffer ? new Uint8Array(raw) : raw instanceof Uint8Array ? raw : null;
    if (!data) { this.opts.onError?.('server sent a text frame; the protocol is binary'); return; }
    this.bytesIn += data.length;
    try {
      const msg = decodeServerMessage(data);
      const m = msg.message;
      if (m.case === 'ready') this.onReady(m.value.modelId, m.value.modelName, m.value.sampleRate, m.value.algorithmicLatencySamples, m.value.maxAudioChunkSamples, m.value.faps!);
      else if (m.case === 'faps') this.onFaps(m.value);
      else if (m.case === 'error') this.opts.onError?.(m.value.message, m.value.code);
      else if (m.case === 'end') this.opts.onState?.('ended');
    } catch (e) {
      this.opts.onError?.(e instanceof WireError ? `bad message from server: ${e.message}` : String(e));
    }
  }

  private onReady(modelId: string, modelName: string, rate: number, latencySamples: number, maxChunk: number, faps: FapStream): void {
    this.modelRate = rate;
    this.decoder = new FapDecoder(faps);
    this.fapIds = [...faps.fapIds];
    if (!this.jitter || this.jitter.nFaps !== this.fapIds.length) this.jitter = new JitterBuffer({ nFaps: this.fapIds.length, capacity: 512 });
    else this.jitter.reset();
    const chunk = Math.min(4096, Math.floor((maxChunk * this.opts.inputRate) / rate) - 16);
    if (!this.resampler || this.resampler.outRate !== rate) {
      this.resampler = new Resampler(this.opts.inputRate, rate, { maxChunk: chunk });
      this.resampled = new Float32Array(this.resampler.maxOutput(chunk));
      this.pcm = new Uint8Array(2 * this.resampled.length);
    }
    this.playoutDelay = latencySamples / rate + (this.opts.jitterMargin ?? 0.08);
    this.ready = true;
    this.opts.onReady?.({ modelId, modelName, fapIds: this.fapIds, playoutDelay: this.playoutDelay, sampleRate: rate });
    this.opts.onState?.('ready');
    const pending = this.pending;
    this.pending = []; this.pendingSamples = 0;
    for (const p of pending) this.pushAudio(p);
  }

  private onFaps(frames: Parameters<FapDecoder['push']>[0]): void {
    if (!this.decoder || !this.jitter) return;
    const got = this.decoder.push(frames);
    if (!got) return;
    const n = this.decoder.nFaps;
    const count = got.values.length / n;
    for (let i = 0; i < count; i++) {
      const t = this.frameTime(this.decoder.frameSample(got.firstFrame + i), this.modelRate);
      this.jitter.push(t, got.values, i * n);
      this.lastHeadroom = t - this.playoutTimeAt();
    }
    this.framesReceived += count;
  }
}
