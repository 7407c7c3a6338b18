// Convergence of the adaptive estimates at a glance, from the samples drawn so far.
//
// Settling: an estimate has converged at the first time after which it stays within ±5 % of
// its true value until the last sample. A true value of 0 has no relative band; there the band
// is ±5 % of the half-width of the estimate's bounds (θ_max − θ_min)/2.
// Drift: an estimate drifts when it has moved in one direction (reversals smaller than 1 % of
// its bounds' width ignored) for at least DRIFT_MIN_S by at least 5 % of that width without
// settling: the adaptation keeps integrating an error the model does not explain.

export const BAND = 0.05;
export const DRIFT_MIN_S = 10;
const REVERSAL = 0.01;

/** The ± band around `truth` (see above). */
export function band(truth, lo, hi) {
  if (truth == null) return null;
  return truth !== 0 ? BAND * Math.abs(truth) : BAND * Math.abs(hi - lo) / 2;
}

/**
 * Settling time of samples (t, x) to `truth` within `tol`: {settledAt, error} where settledAt
 * is null when the last sample is outside the band, and error is the last (x − truth).
 */
export function settling(t, x, truth, tol) {
  let last = x.length - 1;
  while (last >= 0 && x[last] == null) last--;
  if (truth == null || tol == null || last < 0) return { settledAt: null, error: null };
  const error = x[last] - truth;
  if (Math.abs(error) > tol) return { settledAt: null, error };
  let i = last;
  while (i > 0 && (x[i - 1] == null || Math.abs(x[i - 1] - truth) <= tol)) i--;
  return { settledAt: t[i], error };
}

/** How long and how far the samples have moved in one direction up to the last one. */
export function drift(t, x, lo, hi) {
  const width = Math.abs(hi - lo) || 1;
  const idx = [];
  for (let i = 0; i < x.length; i++) if (x[i] != null) idx.push(i);
  if (idx.length < 2) return { seconds: 0, change: 0, drifting: false };
  const end = idx.at(-1);
  let dir = 0;
  let extreme = x[end];
  let start = end;
  for (let k = idx.length - 2; k >= 0; k--) {
    const i = idx[k];
    const d = Math.sign(x[end] - x[i]);
    if (dir === 0 && Math.abs(x[end] - x[i]) > REVERSAL * width) dir = d;
    // walking back in time, a drift in direction `dir` means the samples keep moving away
    if (dir !== 0 && (x[i] - extreme) * dir > REVERSAL * width) break;
    if (dir === 0 || (x[i] - extreme) * dir < 0) extreme = x[i];
    start = i;
  }
  const seconds = t[end] - t[start];
  const change = x[end] - x[start];
  return { seconds, change, drifting: seconds >= DRIFT_MIN_S && Math.abs(change) >= BAND * width };
}
