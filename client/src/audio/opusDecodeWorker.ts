// A WebCodecs AudioDecoder off the page's main thread: packets in, float audio out (transferred), in order.
// The classroom decodes relayed voices here so that decoding is not queued behind the page's rendering.
/// <reference lib="webworker" />
let decoder: AudioDecoder | null = null;
let rate = 16000;
let timestamp = 0;
const ids: number[] = [];

function open(): AudioDecoder {
  const dec = new AudioDecoder({
    output: (data) => {
      const id = ids.shift();
      const out = new Float32Array(data.numberOfFrames);
      data.copyTo(out, { planeIndex: 0, format: 'f32-planar' });
      const sampleRate = data.sampleRate;
      data.close();
      (self as unknown as Worker).postMessage({ id, samples: out, sampleRate }, [out.buffer]);
    },
    error: (e) => { decoder = null; ids.length = 0; (self as unknown as Worker).postMessage({ error: e.message }); },
  });
  dec.configure({ codec: 'opus', sampleRate: rate, numberOfChannels: 1 });
  return dec;
}

self.onmessage = (e: MessageEvent) => {
  const m = e.data as { rate?: number; close?: boolean; id?: number; packet?: Uint8Array; duration?: number };
  if (m.rate) { rate = m.rate; return; }
  if (m.close) { if (decoder && decoder.state !== 'closed') decoder.close(); decoder = null; return; }
  if (!decoder || decoder.state === 'closed') decoder = open();
  ids.push(m.id!);
  decoder.decode(new EncodedAudioChunk({ type: 'key', timestamp, duration: m.duration!, data: m.packet as Uint8Array<ArrayBuffer> }));
  timestamp += m.duration!;
};
