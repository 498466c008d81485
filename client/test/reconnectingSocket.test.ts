import { describe, expect, it } from 'vitest';
import { ReconnectingSocket, type SocketLike, type Timers } from '../src/net/reconnectingSocket';

class FakeTimers implements Timers {
  now = 0;
  private q: { at: number; fn: () => void; id: number }[] = [];
  private next = 1;
  setTimeout(fn: () => void, ms: number) { const id = this.next++; this.q.push({ at: this.now + ms, fn, id }); return id; }
  clearTimeout(h: unknown) { this.q = this.q.filter((t) => t.id !== h); }
  advance(ms: number) {
    const end = this.now + ms;
    for (;;) {
      this.q.sort((a, b) => a.at - b.at);
      const t = this.q[0];
      if (!t || t.at > end) break;
      this.q.shift(); this.now = t.at; t.fn();
    }
    this.now = end;
  }
  get pending() { return this.q.length; }
}

class FakeSocket implements SocketLike {
  binaryType = 'blob'; readyState = 0; bufferedAmount = 0;
  onopen: SocketLike['onopen'] = null; onmessage: SocketLike['onmessage'] = null;
  onclose: SocketLike['onclose'] = null; onerror: SocketLike['onerror'] = null;
  sent: Uint8Array[] = []; closed: number | null = null;
  send(d: Uint8Array) { this.sent.push(d); }
  close(code = 1000) { this.closed = code; }
  open() { this.readyState = 1; this.onopen?.({}); }
  drop(code = 1006) { this.readyState = 3; this.onclose?.({ code, reason: '' }); }
}

function setup(extra: Partial<ConstructorParameters<typeof ReconnectingSocket>[0]> = {}) {
  const timers = new FakeTimers();
  const sockets: FakeSocket[] = [];
  const states: string[] = [];
  const rs = new ReconnectingSocket({
    url: 'ws://x/ws/synthesize', timers, random: () => 0.5, initialDelayMs: 100, maxDelayMs: 1000,
    factory: () => { const s = new FakeSocket(); sockets.push(s); return s; },
    onState: (s) => states.push(s), ...extra,
  });
  return { rs, timers, sockets, states };
}

describe('ReconnectingSocket', () => {
  it('connects, sends only while open, reconnects after a drop', () => {
    const opened: number[] = [];
    const { rs, timers, sockets } = setup({ onOpen: (_s, n) => opened.push(n) });
    rs.start();
    expect(sockets.length).toBe(1);
    expect(sockets[0].binaryType).toBe('arraybuffer');
    expect(rs.send(new Uint8Array([1]))).toBe(false);
    sockets[0].open();
    expect(rs.send(new Uint8Array([2]))).toBe(true);
    sockets[0].drop(1006);
    expect(rs.state).toBe('waiting');
    timers.advance(99);
    expect(sockets.length).toBe(1);
    timers.advance(1);
    expect(sockets.length).toBe(2);
    sockets[1].open();
    expect(opened).toEqual([1, 2]);
  });

  it('backs off exponentially up to the cap while connects fail, and resets after success', () => {
    const { rs, timers, sockets } = setup();
    rs.start();
    const delays: number[] = [];
    for (let i = 0; i < 6; i++) { sockets[sockets.length - 1].drop(1006); delays.push(rs.lastDelayMs); timers.advance(rs.lastDelayMs); }
    expect(delays).toEqual([100, 200, 400, 800, 1000, 1000]);
    sockets[sockets.length - 1].open();
    sockets[sockets.length - 1].drop(1006);
    expect(rs.lastDelayMs).toBe(100);
  });

  it('does not retry after fatal close codes or stop()', () => {
    const closes: [number, boolean][] = [];
    const { rs, timers, sockets } = setup({ onClose: (c, _r, retry) => closes.push([c, retry]) });
    rs.start(); sockets[0].open(); sockets[0].drop(4004); // unknown model
    timers.advance(10000);
    expect(sockets.length).toBe(1);
    expect(rs.state).toBe('stopped');
    expect(closes).toEqual([[4004, false]]);
    rs.start(); sockets[1].open();
    rs.stop();
    expect(sockets[1].closed).toBe(1000);
    timers.advance(10000);
    expect(sockets.length).toBe(2);
    expect(timers.pending).toBe(0);
  });

  it('retries "too many sessions" and "shutting down"', () => {
    const { rs, timers, sockets } = setup();
    rs.start(); sockets[0].open(); sockets[0].drop(4010);
    timers.advance(1000);
    expect(sockets.length).toBe(2);
    sockets[1].open(); sockets[1].drop(4016);
    timers.advance(1000);
    expect(sockets.length).toBe(3);
  });

  it('gives up after maxAttempts consecutive failures', () => {
    const { rs, timers, sockets } = setup({ maxAttempts: 3 });
    rs.start();
    for (let i = 0; i < 5; i++) { sockets[sockets.length - 1]?.drop(1006); timers.advance(5000); }
    expect(sockets.length).toBe(3);
    expect(rs.state).toBe('stopped');
  });
});
