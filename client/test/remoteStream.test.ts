import { create } from '@bufbuild/protobuf';
import { describe, expect, it } from 'vitest';
import { encodeFapFrames } from '../src/net/codec';
import { AudioChunkSchema, FapStreamSchema } from '../src/net/gen/mouthpiece/v1/stream_pb';
import { RemoteStream } from '../src/net/remoteStream';

// A stand-in for the page's AudioContext: records what was scheduled when (the logic under test is ours).
function fakeContext() {
  const started: { at: number; n: number }[] = [];
  const ctx = {
    currentTime: 1, sampleRate: 48000, destination: {},
    createGain: () => ({ gain: { value: 1 }, connect() {}, disconnect() {} }),
    createBuffer: (_c: number, n: number) => ({ length: n, getChannelData: () => new Float32Array(n) }),
    createBufferSource: () => {
      const src = { buffer: null as { length: number } | null, connect() {}, start(at: number) { started.push({ at, n: src.buffer!.length }); } };
      return src;
    },
  };
  return { ctx: ctx as unknown as AudioContext, started, raw: ctx };
}
const faps = create(FapStreamSchema, { fapIds: [51, 52], units: [1, 1], quantSteps: [8, 8], sampleRate: 16000, framePeriodSamples: 640, keyframeInterval: 25 });
const chunk = (sequence: number, n = 320) => create(AudioChunkSchema, { sequence, samples: new Uint8Array(2 * n) });

describe('RemoteStream', () => {
  it('from the first chunk: exact timeline, frames keyed by their audio time', () => {
    const { ctx, started } = fakeContext();
    const s = new RemoteStream(ctx, faps, 16000, 0.096, 0.06);
    s.onAudio(chunk(0), 0n); s.onAudio(chunk(1), 320n);
    expect(started.map((x) => x.at)).toEqual([1 + s.player.scheduler.delay, 1 + s.player.scheduler.delay + 0.02]);
    s.onFaps(encodeFapFrames([1, 2, 3, 4], 2, 0n, null));
    expect(s.frames).toBe(2);
    expect(s.jitter.newestTime).toBeCloseTo(0.04, 9);
    expect(s.player.samples).toBe(640);
  });

  it('a late joiner plays its first chunk at once, at that chunk\'s exact place in the FAP time base', () => {
    const { ctx, started } = fakeContext();
    const s = new RemoteStream(ctx, faps, 16000, 0.096, 0.06);
    const first = 57 * 320 + 13; // any place, not a multiple of the chunk size
    s.onAudio(chunk(57), BigInt(first));
    s.onAudio(chunk(58, 100), BigInt(first + 320));
    expect(started.map((x) => x.n)).toEqual([320, 100]);
    expect(s.stale).toBe(0);
    expect(s.lost).toBe(0);
    expect(s.player.samples).toBe(first + 420);
    const delay = s.player.scheduler.delay;
    expect(started[0].at).toBeCloseTo(1 + delay, 9); // heard `delay` after it arrived
    expect(started[1].at - started[0].at).toBeCloseTo(0.02, 9);
    // the clock: the chunk's first sample is audible exactly when its context time comes
    expect(s.player.scheduler.streamTime(started[0].at)).toBeCloseTo(first / 16000, 9);
    // frame n depicts sample n × 640: the frame at the chunk's start is keyed to the same stream time
    s.onFaps(encodeFapFrames([0, 0, 8, 8], 2, 29n, null)); // keyframe: frames 29, 30
    expect(s.jitter.newestTime).toBeCloseTo((30 * 640) / 16000, 9);
    expect(s.player.levels.end).toBeCloseTo((first + 420) / 16000, 9); // level track on the same timeline
  });

  it('lost chunks (a jump of first_sample) leave a gap of exactly the missing samples, whatever their sizes', () => {
    const { ctx, started } = fakeContext();
    const s = new RemoteStream(ctx, faps, 16000, 0.096);
    s.onAudio(chunk(0, 320), 0n);
    s.onAudio(chunk(1, 100), 320n);
    // chunks 2 (50 samples) and 3 (4096 samples) were dropped by the server's drop-oldest queue
    s.onAudio(chunk(4, 320), BigInt(320 + 100 + 50 + 4096));
    expect(s.lost).toBe(2);
    expect(s.lostSamples).toBe(4146);
    expect(started[2].at - started[0].at).toBeCloseTo((320 + 100 + 4146) / 16000, 9);
    expect(s.player.samples).toBe(320 + 100 + 4146 + 320);
  });

  it('across a mute the sequence jumps but first_sample is contiguous: nothing lost, no gap in the timeline', () => {
    const { ctx, started, raw } = fakeContext();
    const s = new RemoteStream(ctx, faps, 16000, 0.096);
    s.onAudio(chunk(0), 0n); s.onAudio(chunk(1), 320n);
    raw.currentTime = 5; // they were muted for a few seconds: chunks 2..9 were never relayed
    s.onAudio(chunk(10), 640n);
    expect(s.lost).toBe(0);
    expect(s.player.samples).toBe(960);
    expect(s.player.scheduler.reanchors).toBe(1); // plays after the silence, still at stream time 0.04
    expect(s.player.scheduler.streamTime(started[2].at)).toBeCloseTo(0.04, 9);
  });

  it('a chunk behind the timeline is not played over queued audio', () => {
    const { ctx, started } = fakeContext();
    const s = new RemoteStream(ctx, faps, 16000, 0.096);
    s.onAudio(chunk(0), 0n); s.onAudio(chunk(1), 100n);
    expect(started.length).toBe(1);
    expect(s.stale).toBe(1);
  });

  it('the speaker\'s own latency is the floor of the playout delay', () => {
    const { ctx } = fakeContext();
    const slow = new RemoteStream(ctx, faps, 16000, 0.25, 0.06);
    const fast = new RemoteStream(ctx, faps, 16000, 0.05, 0.06);
    expect(slow.player.scheduler.delay).toBeCloseTo(0.31, 9);
    expect(fast.player.scheduler.delay).toBeCloseTo(0.11, 9);
    expect(slow.delay.floor).toBe(0.25);
  });
});
