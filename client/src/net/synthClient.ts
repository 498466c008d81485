// One live synthesis stream over WebSocket /ws/synthesize: Hello -> Ready, audio chunks out (resampled to the
// model's rate, PCM16), FAP frames in -> decoded -> jitter buffer keyed by audio time. Survives reconnects: each
// connection is a new server stream, mapped onto the client's continuous audio timeline by its start sample.
import { AudioUplink, type OpusUplinkOptions } from './audioUplink';
import {
  decodeServerMessage, encodeClientMessage, endMessage, FapDecoder, helloMessage, WireError,
  type FapStream,
} from './codec';
import { DelayEstimator } from './delayEstimator';
import { JitterBuffer } from './jitterBuffer';
import { browserSocketDeps, ReconnectingSocket, type SocketLike, type SocketState, type Timers } from './reconnectingSocket';

export interface SynthClientOptions {
  url: string;
  /** Rate of the audio handed to pushAudio(). */
  inputRate: number;
  modelId?: string;
  fapRate?: number;
  /** FAP frames the server holds per message, in ms (fewer bytes, more latency; undefined = server default). */
  fapBatchMs?: number;
  /** Send Opus (WebCodecs) instead of PCM16: check `opusSupported()` first. */
  opus?: OpusUplinkOptions;
  /** Extra playout delay beyond the server's algorithmic latency (network jitter), seconds. */
  jitterMargin?: number;
  /** Follow the observed frame arrival (DelayEstimator) instead of a fixed latency + margin. */
  adaptiveDelay?: boolean;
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
  private helloBytes = 0;
  get bytesOut(): number { return this.helloBytes + this.uplink.bytesOut; }
  framesReceived = 0;
  /** Headroom (s) of the latest frame at arrival: its audio time minus the playout time then (negative = late). */
  lastHeadroom = NaN;
  playoutTimeAt: () => number = () => 0;
  /** Adaptive playout delay (when opts.adaptiveDelay): follows late frames up, relaxes slowly. */
  delay: DelayEstimator | null = null;
  private decoder: FapDecoder | null = null;
  private readonly uplink: AudioUplink;
  private ready = false;
  private streamStart = 0; // client timeline sample at which the current server stream began
  private modelRate = 16000;

  constructor(private readonly opts: SynthClientOptions) {
    this.uplink = new AudioUplink(opts.inputRate, (d) => this.socket.send(d), 5, opts.opus);
    this.uplink.onError = (m) => opts.onError?.(m);
    this.socket = new ReconnectingSocket({
      url: opts.url,
      ...browserSocketDeps(opts),
      onOpen: () => this.onOpen(),
      onMessage: (d) => this.onMessage(d),
      onState: (s) => opts.onState?.(s),
      onClose: (code, reason, retry) => {
        this.ready = false;
        this.uplink.disconnect();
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
    // Opus: the server's time base is the decoded audio, which lags the captured by the encoder's look-ahead
    return (this.streamStart + frameSample - this.uplink.delaySamples) / rate;
  }

  /** Microphone/file audio at inputRate; resampled and sent when connected (dropped while disconnected). */
  pushAudio(samples: Float32Array): void {
    this.uplink.push(samples);
  }

  private onOpen(): void {
    this.ready = false;
    this.uplink.reset();
    this.streamStart = this.uplink.sentSamples;
    const data = encodeClientMessage(helloMessage({ modelId: this.opts.modelId, sampleRate: 0, fapRate: this.opts.fapRate ?? 25, fapBatchMs: this.opts.fapBatchMs, encoding: this.uplink.encoding }));
    this.socket.send(data);
    this.helloBytes += data.length;
  }

  private onMessage(raw: unknown): void {
    const data = raw instanceof ArrayBuffer ? new Uint8Array(raw) : raw instanceof Uint8Array ? raw : null;
    if (!data) { this.opts.onError?.('server sent a text frame; the protocol is binary'); return; }
    this.bytesIn += data.length;
    try {
      const msg = decodeServerMessage(data);
      const m = msg.message;
      if (m.case === 'ready') this.onReady(m.value.modelId, m.value.modelName, m.value.sampleRate, m.value.algorithmicLatencySamples + Math.round(m.value.fapBatchMs / 1000 * m.value.sampleRate), m.value.maxAudioChunkSamples, m.value.faps!);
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
    this.playoutDelay = latencySamples / rate + (this.opts.jitterMargin ?? 0.08);
    if (this.opts.adaptiveDelay) {
      this.delay = new DelayEstimator({ floor: latencySamples / rate, margin: this.opts.jitterMargin ?? 0.04 });
      this.playoutDelay = this.delay.delay;
    }
    this.ready = true;
    this.opts.onReady?.({ modelId, modelName, fapIds: this.fapIds, playoutDelay: this.playoutDelay, sampleRate: rate });
    this.opts.onState?.('ready');
    this.uplink.configure(rate, maxChunk);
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
    if (this.delay && count) {
      const now = (typeof performance !== 'undefined' ? performance.now() : Date.now()) / 1000;
      this.playoutDelay = this.delay.observe(this.playoutDelay - this.lastHeadroom, now);
    }
    this.framesReceived += count;
  }
}
