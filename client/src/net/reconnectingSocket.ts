// A WebSocket that reconnects after a dropped connection with capped exponential back-off and jitter.
// Pure logic over an injected socket factory and timer, so it is tested with fakes; the page passes the real
// WebSocket and window timers. Fatal close codes (bad request, unknown model, ...) are not retried.

export interface SocketLike {
  binaryType: string;
  readonly readyState: number;
  bufferedAmount: number;
  onopen: ((ev: unknown) => void) | null;
  onmessage: ((ev: { data: unknown }) => void) | null;
  onclose: ((ev: { code: number; reason: string }) => void) | null;
  onerror: ((ev: unknown) => void) | null;
  send(data: Uint8Array | ArrayBuffer): void;
  close(code?: number, reason?: string): void;
}

export interface Timers {
  setTimeout(fn: () => void, ms: number): unknown;
  clearTimeout(handle: unknown): void;
}

export type SocketState = 'idle' | 'connecting' | 'open' | 'waiting' | 'stopped';

/** The browser's WebSocket and window timers, unless a test injects fakes. */
export function browserSocketDeps(opts: { factory?: (url: string) => SocketLike; timers?: Timers }): {
  factory: (url: string) => SocketLike;
  timers: Timers;
} {
  return {
    factory: opts.factory ?? ((u) => new WebSocket(u) as unknown as SocketLike),
    timers: opts.timers ?? { setTimeout: (f, ms) => setTimeout(f, ms), clearTimeout: (h) => clearTimeout(h as number) },
  };
}

export interface ReconnectOptions {
  url: string;
  factory: (url: string) => SocketLike;
  timers: Timers;
  initialDelayMs?: number;
  maxDelayMs?: number;
  factor?: number;
  /** Fraction of the delay randomised (0 = none). */
  jitter?: number;
  random?: () => number;
  /** Give up after this many consecutive failed attempts (Infinity = never). */
  maxAttempts?: number;
  /** Close codes after which no reconnect is attempted. */
  fatalCodes?: ReadonlySet<number>;
  onOpen?: (socket: SocketLike, attempt: number) => void;
  onMessage?: (data: unknown) => void;
  onClose?: (code: number, reason: string, willRetry: boolean) => void;
  onState?: (state: SocketState) => void;
}

/** Close codes after which retrying cannot help (wire ErrorCode + 4000): the request itself is wrong. */
export const FATAL_CLOSE_CODES: ReadonlySet<number> = new Set([
  1000, 4001, 4002, 4003, 4004, 4005, 4006, 4007, 4008, 4009, 4013, 4014,
]);

export class ReconnectingSocket {
  private socket: SocketLike | null = null;
  private timer: unknown = null;
  private failures = 0;
  private _state: SocketState = 'idle';
  readonly opts: Required<Omit<ReconnectOptions, 'onOpen' | 'onMessage' | 'onClose' | 'onState'>> & ReconnectOptions;
  /** Delay (ms) before the most recently scheduled reconnect. */
  lastDelayMs = 0;
  connects = 0;

  constructor(opts: ReconnectOptions) {
    this.opts = {
      initialDelayMs: 500, maxDelayMs: 10000, factor: 2, jitter: 0.2, random: Math.random,
      maxAttempts: Infinity, fatalCodes: FATAL_CLOSE_CODES, ...opts,
    };
  }

  get state(): SocketState { return this._state; }

  start(): void {
    if (this._state !== 'idle' && this._state !== 'stopped') return;
    this.failures = 0;
    this.connect();
  }

  /** Close for good (no reconnect). */
  stop(code = 1000, reason = 'client stopped'): void {
    if (this.timer !== null) { this.opts.timers.clearTimeout(this.timer); this.timer = null; }
    const s = this.socket;
    this.socket = null;
    this.setState('stopped');
    if (s) { s.onclose = null; s.onmessage = null; s.onerror = null; s.onopen = null; s.close(code, reason); }
  }

  /** Send on the open socket; false when not connected (the caller decides whether to drop or queue). */
  send(data: Uint8Array): boolean {
    if (this._state !== 'open' || this.socket === null) return false;
    this.socket.send(data);
    return true;
  }

  get bufferedAmount(): number { return this.socket?.bufferedAmount ?? 0; }

  private setState(s: SocketState): void {
    if (s !== this._state) { this._state = s; this.opts.onState?.(s); }
  }

  private connect(): void {
    this.timer = null;
    this.setState('connecting');
    const s = this.opts.factory(this.opts.url);
    s.binaryType = 'arraybuffer';
    this.socket = s;
    s.onopen = () => {
      if (this.socket !== s) return;
      this.failures = 0;
      this.connects++;
      this.setState('open');
      this.opts.onOpen?.(s, this.connects);
    };
    s.onmessage = (ev) => { if (this.socket === s) this.opts.onMessage?.(ev.data); };
    s.onerror = () => { /* a close event follows */ };
    s.onclose = (ev) => {
      if (this.socket !== s) return;
      this.socket = null;
      const wasOpen = this._state === 'open';
      if (!wasOpen) this.failures++;
      const fatal = this.opts.fatalCodes.has(ev.code);
      const retry = !fatal && this.failures < this.opts.maxAttempts;
      this.opts.onClose?.(ev.code, ev.reason, retry);
      if (!retry) { this.setState('stopped'); return; }
      this.schedule();
    };
  }

  private schedule(): void {
    const o = this.opts;
    const base = Math.min(o.maxDelayMs, o.initialDelayMs * o.factor ** Math.max(0, this.failures - 1));
    const delay = Math.max(0, base * (1 - o.jitter + 2 * o.jitter * o.random()));
    this.lastDelayMs = delay;
    this.setState('waiting');
    this.timer = o.timers.setTimeout(() => this.connect(), delay);
  }
}
