import { create } from '@bufbuild/protobuf';
import { describe, expect, it } from 'vitest';
import { PlayoutScheduler } from '../src/audio/playoutScheduler';
import { Roster } from '../src/net/roster';
import { PresenceEvent, Role, decodeClientMessage, encodeClientMessage as encode, joinMessage, leaveMessage, muteMessage } from '../src/net/codec';
import { ParticipantSchema, PresenceSchema } from '../src/net/gen/mouthpiece/v1/stream_pb';
import { JitterBuffer } from '../src/net/jitterBuffer';

const part = (id: number, name: string, extra: Record<string, unknown> = {}) => create(ParticipantSchema, { id, displayName: name, role: Role.STUDENT, audioSampleRate: 16000, ...extra });
const presence = (event: PresenceEvent, p: ReturnType<typeof part>) => create(PresenceSchema, { event, participant: p });

describe('Roster', () => {
  it('builds from RoomState without myself, then follows presence', () => {
    const r = new Roster();
    const c0 = r.reset('room1', 3, [part(1, 'Ada', { role: Role.TEACHER }), part(3, 'me')]);
    expect(c0.map((c) => [c.kind, c.member.name, c.member.role])).toEqual([['joined', 'Ada', 'teacher']]);
    expect(r.apply(presence(PresenceEvent.JOINED, part(2, 'Bea')))?.kind).toBe('joined');
    const u = r.apply(presence(PresenceEvent.UPDATED, part(2, 'Bea', { muted: true, speaking: false })));
    expect(u?.kind).toBe('updated');
    expect(r.members.get(2)?.muted).toBe(true);
    expect(r.apply(presence(PresenceEvent.UPDATED, part(3, 'me')))).toBeNull(); // about myself
    expect(r.apply(presence(PresenceEvent.LEFT, create(ParticipantSchema, { id: 1 })))?.member.name).toBe('Ada');
    expect(r.apply(presence(PresenceEvent.LEFT, create(ParticipantSchema, { id: 9 })))).toBeNull();
    expect([...r.members.keys()]).toEqual([2]);
  });

  it('carries each participant\'s own algorithmic latency (s), kept when an update omits it', () => {
    const r = new Roster();
    const fs = { sampleRate: 16000, framePeriodSamples: 640, fapIds: [51], units: [1], quantSteps: [8] };
    r.reset('x', 1, [part(2, 'Bea', { algorithmicLatencySamples: 2720, faps: fs }), part(4, 'Cy')]);
    expect(r.members.get(2)?.latency).toBeCloseTo(0.17, 12);
    expect(r.members.get(4)?.latency).toBe(0); // not told
    r.apply(presence(PresenceEvent.UPDATED, part(2, 'Bea', { muted: true })));
    expect(r.members.get(2)?.latency).toBeCloseTo(0.17, 12);
  });

  it('a new RoomState (after a reconnect) reports who is gone', () => {
    const r = new Roster();
    r.reset('x', 1, [part(2, 'Bea'), part(4, 'Cy')]);
    const c = r.reset('x', 5, [part(2, 'Bea')]);
    expect(c.map((x) => `${x.kind}:${x.member.id}`)).toEqual(['updated:2', 'left:4']);
  });
});

describe('room messages', () => {
  it('encode to valid ClientMessages', () => {
    const j = decodeClientMessage(encode(joinMessage({ room: 'r-1', displayName: 'Ada', role: Role.TEACHER }))).message;
    expect(j.case === 'join' && [j.value.room, j.value.displayName, j.value.role]).toEqual(['r-1', 'Ada', Role.TEACHER]);
    const m = decodeClientMessage(encode(muteMessage(true))).message;
    expect(m.case === 'mute' && m.value.muted).toBe(true);
    expect(decodeClientMessage(encode(leaveMessage())).message.case).toBe('leave');
  });
});

describe('PlayoutScheduler', () => {
  it('plays each chunk delay after the first arrival, on one timeline', () => {
    const s = new PlayoutScheduler(0.2);
    expect(s.schedule(0, 10, 0.02)).toBeCloseTo(10.2, 9);
    expect(s.schedule(0.02, 10.03, 0.02)).toBeCloseTo(10.22, 9); // arrived a little late: still on time
    expect(s.streamTime(10.21)).toBeCloseTo(0.01, 9);
    expect(s.reanchors).toBe(0);
  });

  it('a late chunk moves the anchor; the clock holds during the gap and never runs back', () => {
    const s = new PlayoutScheduler(0.2);
    s.schedule(0, 10, 0.5); // 0..0.5 plays 10.2..10.7
    const at = s.schedule(0.5, 10.9, 0.1); // should have started at 10.7: late
    expect(s.reanchors).toBe(1);
    expect(at).toBeCloseTo(11.1, 9);
    expect(s.streamTime(10.6)).toBeCloseTo(0.4, 9); // old audio still playing
    expect(s.streamTime(10.9)).toBeCloseTo(0.5, 9); // gap: held at the last queued sample
    expect(s.streamTime(11.15)).toBeCloseTo(0.55, 9);
    let prev = -Infinity;
    for (let c = 10.2; c < 11.3; c += 0.01) { const t = s.streamTime(c); expect(t).toBeGreaterThanOrEqual(prev - 1e-12); prev = t; }
  });

  it('a raised delay applies at the next chunk', () => {
    const s = new PlayoutScheduler(0.1);
    s.schedule(0, 0, 0.02);
    s.setDelay(0.3);
    expect(s.schedule(0.02, 0.01, 0.02)).toBeCloseTo(0.31, 9);
    expect(s.delay).toBe(0.3);
  });
});

describe('JitterBuffer.rewind', () => {
  it('accepts frames again after the clock went back', () => {
    const jb = new JitterBuffer({ nFaps: 1 });
    const out = new Float32Array(1);
    jb.sample(5, out);
    expect(jb.push(1, [1])).toBe(false);
    jb.rewind(1);
    expect(jb.push(1, [1])).toBe(true);
  });
});
