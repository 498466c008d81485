// AudioWorklet processor for microphone capture: moves 128-frame quanta into preallocated blocks (BlockPacker)
// and transfers each full block to the main thread, which resamples, converts to PCM16 and sends it.
// process() allocates nothing; buffers come back through the port for reuse.
import { BlockPacker } from './blockPacker';

declare const sampleRate: number;
declare class AudioWorkletProcessor {
  readonly port: MessagePort;
  constructor(options?: unknown);
}
declare function registerProcessor(name: string, ctor: unknown): void;

interface CaptureOptions { blockSize?: number; poolSize?: number }

class CaptureProcessor extends AudioWorkletProcessor {
  private readonly packer: BlockPacker;
  private readonly emit: (block: Float32Array, start: number) => void;
  private readonly message = { type: 'block' as const, block: null as Float32Array | null, start: 0, dropped: 0 };
  private readonly transfer: ArrayBuffer[] = [new ArrayBuffer(0)];
  private running = true;

  constructor(options?: { processorOptions?: CaptureOptions }) {
    super(options);
    const o = options?.processorOptions ?? {};
    this.packer = new BlockPacker(o.blockSize ?? 2048, o.poolSize ?? 16);
    this.emit = (block, start) => {
      this.message.block = block;
      this.message.start = start;
      this.message.dropped = this.packer.dropped;
      this.transfer[0] = block.buffer as ArrayBuffer;
      this.port.postMessage(this.message, this.transfer);
      this.message.block = null;
    };
    this.port.onmessage = (ev: MessageEvent) => {
      const d = ev.data as { type: string; block?: Float32Array };
      if (d.type === 'recycle' && d.block) this.packer.recycle(d.block);
      else if (d.type === 'stop') this.running = false;
    };
    this.port.postMessage({ type: 'ready', sampleRate });
  }

  process(inputs: Float32Array[][]): boolean {
    const channel = inputs[0]?.[0];
    if (channel) this.packer.push(channel, this.emit);
    return this.running;
  }
}

registerProcessor('mouthpiece-capture', CaptureProcessor);
