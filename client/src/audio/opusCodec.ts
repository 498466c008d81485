// Opus in the browser through WebCodecs: the uplink encoder (mono, 20 ms packets, CBR) and the decoder of a
// relayed voice. Where the browser lacks WebCodecs Opus the pages fall back to PCM16 (`opusSupported`).
//
// Application: `lowdelay` (CELT only) by default. The face model's MFCCs follow CELT's coded band energies: at
// 24 kbit/s the FAP frames from CELT-decoded speech have r 0.99 against those from the PCM original, SILK
// (`voip`, which alone carries in-band FEC) only 0.76 (benchmarks/opus_fidelity.py). Over a WebSocket nothing is
// lost in transit; what a client drops is concealed by the server's decoder (PLC).

/** Samples of a 20 ms packet at `rate`. */
export const frameSamples = (rate: number): number => Math.round(rate / 50);

export type OpusApplication = 'lowdelay' | 'voip' | 'audio';

/** libopus' look-ahead at `rate` (decoded sample t + delay = input sample t): Fs/400, + Fs/250 unless lowdelay. */
export function opusDelaySamples(rate: number, application: OpusApplication): number {
  return Math.floor(rate / 400) + (application === 'lowdelay' ? 0 : Math.floor(rate / 250));
}

export function opusEncoderConfig(rate: number, bitrate: number, application: OpusApplication): AudioEncoderConfig {
  const opus: Record<string, unknown> = { frameDuration: 20000, application, complexity: 5 };
  if (application !== 'lowdelay') Object.assign(opus, { useinbandfec: true, packetlossperc: 10 });
  return { codec: 'opus', sampleRate: rate, numberOfChannels: 1, bitrate, bitrateMode: 'constant', opus } as AudioEncoderConfig;
}

/** The browser can encode and decode mono Opus at `rate` with this configuration. */
export async function opusSupported(rate = 16000, bitrate = 24000, application: OpusApplication = 'lowdelay'): Promise<boolean> {
  if (typeof AudioEncoder === 'undefined' || typeof AudioDecoder === 'undefined') return false;
  try {
    const enc = await AudioEncoder.isConfigSupported(opusEncoderConfig(rate, bitrate, application));
    const dec = await AudioDecoder.isConfigSupported({ codec: 'opus', sampleRate: rate, numberOfChannels: 1 });
    return !!enc.supported && !!dec.supported;
  } catch {
    return false;
  }
}

/** Pure: arbitrary blocks of samples → whole 20 ms frames (the encoder is fed exactly one packet's worth). */
export class FrameAccumulator {
  private buf: Float32Array<ArrayBuffer>;
  private fill = 0;
  /** Samples handed out in frames so far. */
  emitted = 0;

  constructor(readonly frame: number) { this.buf = new Float32Array(frame); }

  push(samples: ArrayLike<number>, n: number, onFrame: (frame: Float32Array<ArrayBuffer>, first: number) => void): void {
    let i = 0;
    while (i < n) {
      const take = Math.min(this.frame - this.fill, n - i);
      for (let k = 0; k < take; k++) this.buf[this.fill + k] = samples[i + k];
      this.fill += take; i += take;
      if (this.fill === this.frame) {
        onFrame(this.buf, this.emitted);
        this.emitted += this.frame;
        this.buf = new Float32Array(this.frame);
        this.fill = 0;
      }
    }
  }

  reset(): void { this.fill = 0; this.emitted = 0; this.buf = new Float32Array(this.frame); }
}

/** WebCodecs AudioEncoder: model-rate float audio in, one Opus packet per 20 ms out (in order, asynchronously). */
export class OpusUplinkEncoder {
  private encoder: AudioEncoder | null = null;
  private readonly frames: FrameAccumulator;
  private generation = 0;
  errors = 0;

  constructor(readonly rate: number, readonly bitrate: number, readonly application: OpusApplication,
    private readonly onPacket: (packet: Uint8Array, samples: number) => void,
    private readonly onError: (message: string) => void = () => {}) {
    this.frames = new FrameAccumulator(frameSamples(rate));
  }

  get delaySamples(): number { return opusDelaySamples(this.rate, this.application); }

  private open(): AudioEncoder {
    const gen = this.generation;
    const frame = this.frames.frame;
    const enc = new AudioEncoder({
      output: (chunk) => {
        if (gen !== this.generation) return; // from a stream that was reset: not ours any more
        const bytes = new Uint8Array(chunk.byteLength);
        chunk.copyTo(bytes);
        this.onPacket(bytes, frame);
      },
      error: (e) => { this.errors++; this.encoder = null; this.onError(`Opus encoder: ${e.message}`); },
    });
    enc.configure(opusEncoderConfig(this.rate, this.bitrate, this.application));
    return enc;
  }

  push(samples: Float32Array, n: number): void {
    this.frames.push(samples, n, (frame, first) => {
      if (!this.encoder || this.encoder.state === 'closed') this.encoder = this.open();
      const data = new AudioData({ format: 'f32', sampleRate: this.rate, numberOfFrames: frame.length, numberOfChannels: 1,
        timestamp: Math.round((first * 1e6) / this.rate), data: frame });
      this.encoder.encode(data);
      data.close();
    });
  }

  /** A new connection: a fresh encoder (the server's decoder is new too); packets still in flight are dropped. */
  reset(): void {
    this.generation++;
    if (this.encoder && this.encoder.state !== 'closed') this.encoder.close();
    this.encoder = null;
    this.frames.reset();
  }
}

/** WebCodecs AudioDecoder for one relayed voice: packets in, float audio out in order with what came with them.
 * In a dedicated Worker where the page can start one (`useWorker`): on a busy page (software WebGL on two cores)
 * the decoder's output, queued behind rendering on the main thread, came up to 3 s late. */
export class OpusPlayoutDecoder<T> {
  private decoder: AudioDecoder | null = null;
  private readonly pending: T[] = [];
  private timestamp = 0;
  private worker: Worker | null = null;
  private readonly byId = new Map<number, T>();
  private nextId = 0;
  errors = 0;
  decodedRate = 0;

  constructor(readonly rate: number, private readonly onAudio: (samples: Float32Array, rate: number, meta: T) => void,
    private readonly onError: (message: string) => void = () => {}, useWorker = typeof Worker !== 'undefined') {
    if (useWorker) {
      try {
        this.worker = new Worker(new URL('./opusDecodeWorker.ts', import.meta.url), { type: 'module' });
        this.worker.postMessage({ rate });
        this.worker.onmessage = (e: MessageEvent) => {
          const m = e.data as { id?: number; samples?: Float32Array; sampleRate?: number; error?: string };
          if (m.error !== undefined) { this.errors++; this.byId.clear(); this.onError(`Opus decoder: ${m.error}`); return; }
          const meta = this.byId.get(m.id!);
          this.byId.delete(m.id!);
          this.decodedRate = m.sampleRate!;
          if (meta !== undefined) this.onAudio(m.samples!, m.sampleRate!, meta);
        };
      } catch {
        this.worker = null;
      }
    }
  }

  private open(): AudioDecoder {
    const dec = new AudioDecoder({
      output: (data) => {
        const meta = this.pending.shift();
        const n = data.numberOfFrames;
        const out = new Float32Array(n);
        data.copyTo(out, { planeIndex: 0, format: 'f32-planar' });
        this.decodedRate = data.sampleRate;
        data.close();
        if (meta !== undefined) this.onAudio(out, this.decodedRate, meta);
      },
      error: (e) => { this.errors++; this.decoder = null; this.pending.length = 0; this.onError(`Opus decoder: ${e.message}`); },
    });
    dec.configure({ codec: 'opus', sampleRate: this.rate, numberOfChannels: 1 });
    return dec;
  }

  decode(packet: Uint8Array, durationSamples: number, meta: T): void {
    if (this.worker) {
      const id = this.nextId++;
      this.byId.set(id, meta);
      this.worker.postMessage({ id, packet, duration: Math.round((durationSamples * 1e6) / this.rate) });
      return;
    }
    if (!this.decoder || this.decoder.state === 'closed') this.decoder = this.open();
    this.pending.push(meta);
    const duration = Math.round((durationSamples * 1e6) / this.rate);
    this.decoder.decode(new EncodedAudioChunk({ type: 'key', timestamp: this.timestamp, duration, data: packet as Uint8Array<ArrayBuffer> }));
    this.timestamp += duration;
  }

  close(): void {
    this.worker?.terminate();
    this.worker = null;
    if (this.decoder && this.decoder.state !== 'closed') this.decoder.close();
    this.decoder = null;
  }
}
