// SynthClient's protocol side against a fake socket: the FAP batching it asks for in Hello, and the playout delay it
// derives from Ready (the server's algorithmic latency plus the batching in effect plus the jitter margin).
import { create } from '@bufbuild/protobuf';
import { describe, expect, it } from 'vitest';
import { decodeClientMessage, encodeServerMessage } from '../src/net/codec';
import { FapStreamSchema, FapUnit, ReadySchema, SampleEncoding, ServerMessageSchema } from '../src/net/gen/mouthpiece/v1/stream_pb';
import type { SocketLike, Timers } from '../src/net/reconnectingSocket';
import { SynthClient } from '../src/net/synthClient';

class FakeSocket implements SocketLike {
  binaryType = 'blob'; readyState = 0; bufferedAmount = 0;
  onopen: SocketLike['onopen'] = null; onmessage: SocketLike['onmessage'] = null;
  onclose: SocketLike['onclose'] = null; onerror: SocketLike['onerror'] = null;
  sent: Uint8Array[] = [];
  send(d: Uint8Array) { this.sent.push(d); }
  close() { this.readyState = 3; }
  open() { this.readyState = 1; this.onopen?.({}); }
  receive(bytes: Uint8Array) { this.onmessage?.({ data: bytes.buffer.slice(bytes.byteOffset, bytes.byteOffset + bytes.byteLength) }); }
}

const timers: Timers = { setTimeout: () => 0, clearTimeout: () => undefined };

function connected(fapBatchMs?: number) {
  const sockets: FakeSocket[] = [];
  const client = new SynthClient({ url: 'ws://x/ws/synthesize', inputRate: 16000, fapBatchMs, timers,
    factory: () => { const s = new FakeSocket(); sockets.push(s); return s; } });
  client.start();
  sockets[0].open();
  const hello = decodeClientMessage(sockets[0].sent[0]).message;
  if (hello.case !== 'hello') throw new Error(`first message is ${hello.case}`);
  return { client, socket: sockets[0], hello: hello.value };
}

function ready(fapBatchMs: number): Uint8Array {
  const faps = create(FapStreamSchema, { fapIds: [51, 52, 59, 60], units: [FapUnit.MNS, FapUnit.MNS, FapUnit.MW, FapUnit.MW], quantSteps: [8, 8, 8, 8],
    sampleRate: 16000, framePeriodSamples: 640, keyframeInterval: 25 });
  return encodeServerMessage(create(ServerMessageSchema, { message: { case: 'ready', value: create(ReadySchema, {
    protocolVersion: 1, modelId: 'default', modelName: 'Default', sampleRate: 16000, encoding: SampleEncoding.PCM16LE,
    featureRate: 100, algorithmicLatencySamples: 1536, faps, maxAudioChunkSamples: 16384, fapBatchMs }) } }));
}

describe('SynthClient FAP batching', () => {
  it('asks for the batching it was given, and leaves the field unset otherwise', () => {
    expect(connected(200).hello.fapBatchMs).toBe(200);
    expect(connected(0).hello.fapBatchMs).toBe(0);
    expect(connected().hello.fapBatchMs).toBeUndefined();
  });

  it('delays playout by the batching Ready reports, on top of the algorithmic latency', () => {
    const unbatched = connected();
    unbatched.socket.receive(ready(0));
    const batched = connected(200);
    batched.socket.receive(ready(200));
    expect(unbatched.client.playoutDelay).toBeCloseTo(1536 / 16000 + 0.08, 6);
    expect(batched.client.playoutDelay - unbatched.client.playoutDelay).toBeCloseTo(0.2, 6);
  });
});
