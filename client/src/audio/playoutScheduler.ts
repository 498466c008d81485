// When to play each chunk of a relayed audio stream (another participant's voice): stream time t plays at
// context time anchor + t, with the anchor set so that a chunk plays `delay` seconds after it arrived. The same
// mapping (streamTime) is that stream's playout clock, so lips and voice share one timeline.
//
// A chunk that would start too late (after a mute, a network or page stall, or when the delay was raised) moves
// the anchor later: the audio already queued plays out at the old anchor, then there is a gap, then the new
// anchor. The clock follows exactly that — old mapping until the queued audio has played, held during the gap,
// new mapping after — so it never runs ahead of what is heard. It only goes back after a stretch with no audio
// at all (mute), where it had run past the last sample; `reanchor` reports that so frames can be re-accepted.
// The anchor never moves earlier (that would overlap queued audio); a smaller delay applies at the next re-anchor.

export class PlayoutScheduler {
  /** Context time at which stream time 0 plays (NaN before the first chunk). */
  anchor = NaN;
  reanchors = 0;
  private wantDelay: number;
  private prevAnchor = NaN;
  private switchAt = -Infinity; // context time until which the previous anchor applies
  private holdAt = -Infinity; // stream time held during the gap
  private end = 0; // stream time just after the last scheduled chunk

  constructor(public delay: number, readonly minLead = 0.015) {
    if (!(delay >= 0)) throw new Error(`delay must be >= 0 s, got ${delay}`);
    this.wantDelay = delay;
  }

  /** Change the delay: a larger one takes effect at the next chunk (one gap), a smaller one at the next re-anchor. */
  setDelay(d: number): void { this.wantDelay = d; }

  /**
   * Context time to start the chunk at stream time t lasting `duration` s; `now` = the context's current time.
   * Returns NaN-free times; `reanchored` tells whether this chunk moved the anchor.
   */
  schedule(t: number, now: number, duration = 0): number {
    let at = this.anchor + t;
    const grow = this.wantDelay > this.delay + 0.005;
    if (Number.isNaN(at) || at < now + this.minLead || grow) {
      const fresh = Number.isNaN(this.anchor);
      this.delay = this.wantDelay;
      const anchor = Math.max(now + this.delay - t, fresh ? -Infinity : this.anchor);
      if (!fresh) {
        this.reanchors++;
        this.prevAnchor = this.anchor;
        this.switchAt = this.prevAnchor + Math.min(t, this.end);
        this.holdAt = Math.min(t, this.end);
      }
      this.anchor = anchor;
      at = anchor + t;
    }
    this.end = Math.max(this.end, t + duration);
    return at;
  }

  /** Stream time audible at context time `ctxTime` (NaN before the first chunk). */
  streamTime(ctxTime: number): number {
    if (ctxTime < this.switchAt) return ctxTime - this.prevAnchor;
    return Math.max(this.holdAt, ctxTime - this.anchor);
  }
}
