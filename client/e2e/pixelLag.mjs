// A/V lag seen in pixels (pure; used by the real-browser tests and unit-tested in test/pixelLag.test.mjs).
//
// Each sample is one look at the rendered mouth: `dark` (how dark the mouth region is: an open mouth shows the
// cavity) and `aud` (s), the audio time the page says is audible while that frame is shown. `frames` are the
// FAP frames the page received, [t (s), values] with `values` one number or the frame's whole FAP vector.
// The rendered mouth is a fixed function of the FAP vector it depicts, so for the right lag L the darkness is
// explained by the FAP vector at aud - L. The explanation is a least-squares fit of darkness on every FAP and
// its square (the mouth's darkness is neither linear in one FAP nor independent of the others); the lag is the
// one with the largest R² over -maxMs..maxMs in 5 ms steps, refined by a least-squares parabola through the
// seven lags around the peak. L > 0: the face shows audio from L ms ago.

/** Linear interpolation of a sorted [t, vector] track; null outside it. */
function trackAt(track, t, out) {
  const n = track.length;
  if (!n || t < track[0][0] || t > track[n - 1][0]) return null;
  let lo = 0, hi = n - 1;
  while (hi - lo > 1) { const mid = (lo + hi) >> 1; if (track[mid][0] <= t) lo = mid; else hi = mid; }
  const [ta, va] = track[lo], [tb, vb] = track[hi];
  const w = tb > ta ? (t - ta) / (tb - ta) : 0;
  for (let k = 0; k < va.length; k++) out[k] = va[k] + w * (vb[k] - va[k]);
  return out;
}

/** Solve the symmetric positive (semi)definite system A x = b in place (Gaussian elimination, partial pivots). */
function solve(A, b) {
  const m = b.length;
  for (let c = 0; c < m; c++) {
    let p = c;
    for (let r = c + 1; r < m; r++) if (Math.abs(A[r][c]) > Math.abs(A[p][c])) p = r;
    [A[c], A[p]] = [A[p], A[c]]; [b[c], b[p]] = [b[p], b[c]];
    if (Math.abs(A[c][c]) < 1e-12) continue; // a regressor with no variation: leave its weight 0
    for (let r = c + 1; r < m; r++) {
      const f = A[r][c] / A[c][c];
      for (let k = c; k < m; k++) A[r][k] -= f * A[c][k];
      b[r] -= f * b[c];
    }
  }
  const x = new Array(m).fill(0);
  for (let c = m - 1; c >= 0; c--) {
    if (Math.abs(A[c][c]) < 1e-12) continue;
    let s = b[c];
    for (let k = c + 1; k < m; k++) s -= A[c][k] * x[k];
    x[c] = s / A[c][c];
  }
  return x;
}

/** R² of the least-squares fit of ys on the rows of X (each row: regressors without the constant). */
export function fitR2(X, ys) {
  const n = ys.length, p = X[0].length;
  const mx = new Array(p).fill(0);
  let my = 0;
  for (let i = 0; i < n; i++) { my += ys[i]; for (let k = 0; k < p; k++) mx[k] += X[i][k]; }
  my /= n; for (let k = 0; k < p; k++) mx[k] /= n;
  const sx = mx.map(() => 0); // scale each regressor to unit spread so the ridge below is scale-free
  for (let i = 0; i < n; i++) for (let k = 0; k < p; k++) sx[k] += (X[i][k] - mx[k]) ** 2;
  for (let k = 0; k < p; k++) sx[k] = Math.sqrt(sx[k] / n) || 1;
  const A = Array.from({ length: p }, () => new Array(p).fill(0)), b = new Array(p).fill(0);
  let syy = 0;
  const z = new Array(p);
  for (let i = 0; i < n; i++) {
    for (let k = 0; k < p; k++) z[k] = (X[i][k] - mx[k]) / sx[k];
    const y = ys[i] - my;
    syy += y * y;
    for (let k = 0; k < p; k++) { b[k] += z[k] * y; for (let j = k; j < p; j++) A[k][j] += z[k] * z[j]; }
  }
  for (let k = 0; k < p; k++) { A[k][k] += 1e-9 * n; for (let j = 0; j < k; j++) A[k][j] = A[j][k]; }
  if (!(syy > 0)) return NaN;
  const w = solve(A.map((r) => r.slice()), b.slice());
  let explained = 0; // w · b = the fitted values' sum of squares for least squares
  for (let k = 0; k < p; k++) explained += w[k] * b[k];
  return Math.min(1, Math.max(0, explained / syy));
}

/** Vertex of the least-squares parabola through (xs, ys); NaN when it opens upwards. */
function parabolaVertex(xs, ys) {
  const n = xs.length, x0 = xs[Math.floor(n / 2)];
  let s0 = 0, s1 = 0, s2 = 0, s3 = 0, s4 = 0, t0 = 0, t1 = 0, t2 = 0;
  for (let i = 0; i < n; i++) {
    const x = xs[i] - x0, y = ys[i];
    s0 += 1; s1 += x; s2 += x * x; s3 += x ** 3; s4 += x ** 4; t0 += y; t1 += x * y; t2 += x * x * y;
  }
  const [c, b, a] = solve([[s0, s1, s2], [s1, s2, s3], [s2, s3, s4]], [t0, t1, t2]);
  return a < 0 ? x0 - b / (2 * a) : NaN;
}

/**
 * The lag (ms) that best explains the rendered mouth by the FAP track; `r` is the multiple correlation at that
 * lag, `rAtZero` at lag 0, `n` the number of distinct rendered frames used.
 */
export function pixelLag(samples, frames, maxMs = 200) {
  const track = frames.map(([t, v]) => [t, Array.isArray(v) || ArrayBuffer.isView(v) ? Array.from(v) : [v]]).sort((a, b) => a[0] - b[0]);
  if (!track.length) return { lagMs: NaN, r: NaN, rAtZero: NaN, n: 0 };
  // the same frames at every lag (so R² is compared like with like), one sample per rendered frame (the
  // sampler may look at the same frame twice)
  const first = track[0][0] + maxMs / 1000, last = track[track.length - 1][0] - maxMs / 1000;
  const seen = new Set(), use = [];
  for (const s of samples) {
    if (!Number.isFinite(s.aud) || s.state !== 'interpolated' || s.aud < first || s.aud > last || seen.has(s.aud)) continue;
    seen.add(s.aud); use.push(s);
  }
  const nf = track[0][1].length, v = new Array(nf);
  const r2 = (L) => {
    const X = [], ys = [];
    for (const s of use) {
      trackAt(track, s.aud - L / 1000, v);
      const row = [];
      for (let k = 0; k < nf; k++) row.push(v[k], v[k] * v[k]);
      X.push(row); ys.push(s.dark);
    }
    return ys.length >= Math.max(20, 4 * (2 * nf + 1)) ? fitR2(X, ys) : NaN;
  };
  const lags = [], rs = [];
  let iBest = -1;
  for (let L = -maxMs; L <= maxMs; L += 5) {
    const r = r2(L);
    lags.push(L); rs.push(r);
    if (Number.isFinite(r) && (iBest < 0 || r > rs[iBest])) iBest = lags.length - 1;
  }
  if (iBest < 0) return { lagMs: NaN, r: NaN, rAtZero: NaN, n: use.length };
  let lag = lags[iBest];
  const lo = Math.max(0, iBest - 3), hi = Math.min(lags.length, iBest + 4);
  const xs = lags.slice(lo, hi), ys = rs.slice(lo, hi);
  if (xs.length >= 5 && ys.every(Number.isFinite)) {
    const vx = parabolaVertex(xs, ys);
    if (Math.abs(vx - lag) <= 5) lag = vx;
  }
  return { lagMs: lag, r: Math.sqrt(rs[iBest]), rAtZero: Math.sqrt(r2(0)), n: use.length };
}
