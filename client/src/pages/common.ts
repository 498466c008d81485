// Small helpers shared by the pages.

/** WebSocket origin: `?server=ws://host:port`, else this page's host (ws: or wss: to match the page). */
export function wsOrigin(params: URLSearchParams, loc: { protocol: string; host: string } = location): string {
  const server = params.get('server');
  if (server) return server.replace(/\/$/, '');
  return `${loc.protocol === 'https:' ? 'wss' : 'ws'}://${loc.host}`;
}
