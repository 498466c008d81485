// Who is in the room, as this client knows it: RoomState (answer to Join) then Presence events. Pure state; the
// page renders from the changes apply() reports.
import { PresenceEvent, Role, SampleEncoding, type FapStream, type Participant, type Presence } from './codec';

export interface Member {
  id: number;
  name: string;
  role: 'teacher' | 'student';
  muted: boolean;
  speaking: boolean;
  modelId: string;
  audioRate: number;
  /** Their relayed AudioChunks: PCM16LE samples or Opus packets. */
  audioEncoding: SampleEncoding;
  faps: FapStream | undefined;
  /** Their model's algorithmic latency (s): the floor of their playout delay; 0 = not told (older server). */
  latency: number;
}

export type RosterChange = { kind: 'joined' | 'updated' | 'left'; member: Member };

export function memberOf(p: Participant): Member {
  return {
    id: p.id, name: p.displayName, role: p.role === Role.TEACHER ? 'teacher' : 'student', muted: p.muted,
    speaking: p.speaking, modelId: p.modelId, audioRate: p.audioSampleRate, faps: p.faps,
    audioEncoding: p.audioEncoding === SampleEncoding.OPUS ? SampleEncoding.OPUS : SampleEncoding.PCM16LE,
    latency: p.algorithmicLatencySamples / (p.faps?.sampleRate || p.audioSampleRate || 1),
  };
}

export class Roster {
  selfId = -1;
  room = '';
  readonly members = new Map<number, Member>();

  /** RoomState: my id and everyone else; returns the changes against what was known (after a reconnect). */
  reset(room: string, selfId: number, participants: readonly Participant[]): RosterChange[] {
    const changes: RosterChange[] = [];
    const seen = new Set<number>();
    this.room = room; this.selfId = selfId;
    for (const p of participants) {
      if (p.id === selfId) continue;
      seen.add(p.id);
      changes.push(this.upsert(memberOf(p)));
    }
    for (const [id, m] of this.members) if (!seen.has(id)) { this.members.delete(id); changes.push({ kind: 'left', member: m }); }
    return changes;
  }

  /** One Presence event; null when it changes nothing (e.g. LEFT of an unknown id, or about myself). */
  apply(p: Presence): RosterChange | null {
    const part = p.participant;
    if (!part || part.id === this.selfId) return null;
    if (p.event === PresenceEvent.LEFT) {
      const m = this.members.get(part.id);
      if (!m) return null;
      this.members.delete(part.id);
      return { kind: 'left', member: m };
    }
    if (p.event === PresenceEvent.JOINED || p.event === PresenceEvent.UPDATED) return this.upsert(memberOf(part));
    return null;
  }

  private upsert(m: Member): RosterChange {
    const known = this.members.get(m.id);
    if (known) {
      Object.assign(known, { ...m, faps: m.faps ?? known.faps, audioRate: m.audioRate || known.audioRate, latency: m.latency || known.latency });
      return { kind: 'updated', member: known };
    }
    this.members.set(m.id, m);
    return { kind: 'joined', member: m };
  }
}
