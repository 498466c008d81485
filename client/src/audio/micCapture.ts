// Microphone capture shared by the pages: getUserMedia -> AudioWorklet (capture-worklet.ts, no allocation in the
// audio thread) -> fixed-size blocks on the main thread, each with the context time of its first sample.
import workletUrl from './capture-worklet.ts?worker&url';

export interface MicCapture {
  readonly stream: MediaStream;
  readonly sampleRate: number;
  /** Context time of the first captured sample (NaN until the first block). */
  readonly startAt: number;
  stop(): void;
}

export interface MicOptions {
  blockSize?: number;
  echoCancellation?: boolean;
  /** A block of audio (valid only during the call: it is recycled afterwards) and its context start time. */
  onBlock(block: Float32Array, contextTime: number): void;
}

export async function startMicCapture(ctx: AudioContext, opts: MicOptions): Promise<MicCapture> {
  const stream = await navigator.mediaDevices.getUserMedia({
    audio: { echoCancellation: opts.echoCancellation ?? true, noiseSuppression: false, autoGainControl: true, channelCount: 1 },
  });
  await ctx.audioWorklet.addModule(workletUrl);
  const src = ctx.createMediaStreamSource(stream);
  const node = new AudioWorkletNode(ctx, 'mouthpiece-capture', {
    numberOfInputs: 1, numberOfOutputs: 0, processorOptions: { blockSize: opts.blockSize ?? 1024, poolSize: 16 },
  });
  const rate = ctx.sampleRate;
  const capture = {
    stream, sampleRate: rate, startAt: NaN,
    stop: () => {
      node.port.postMessage({ type: 'stop' });
      node.port.onmessage = null;
      src.disconnect();
      stream.getTracks().forEach((t) => t.stop());
    },
  };
  node.port.onmessage = (ev: MessageEvent) => {
    const d = ev.data as { type: string; block?: Float32Array; start?: number };
    if (d.type !== 'block' || !d.block) return;
    // the block just completed: its first sample was captured block.length samples before now
    if (Number.isNaN(capture.startAt)) capture.startAt = ctx.currentTime - d.block.length / rate;
    opts.onBlock(d.block, capture.startAt + (d.start ?? 0) / rate);
    node.port.postMessage({ type: 'recycle', block: d.block }, [d.block.buffer]);
  };
  src.connect(node);
  return capture;
}
