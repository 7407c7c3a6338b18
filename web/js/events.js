// The dashboard's own events: how one panel tells the others that something changed.
//
// Each is a CustomEvent on `document`, named once here; panels emit and listen through
// `emit` and `on`, never with a string of their own, so a misspelt name fails at once
// instead of being an event nobody hears. (The 3D scene's "progvalve:cursor" and
// "progvalve:run" are window events of the plots, see scene.js.)

/** A request was refused for want of the API token. Detail: the ApiError (its `message`). */
export const AUTH_REQUIRED = "pv:auth-required";
/** A run or several were started. Detail: the run's id, or nothing (a batch, Fig. 3). */
export const RUN_STARTED = "pv:run-started";
/** The run followed in the Run view has finished. Detail: the finished run. */
export const RUN_FINISHED = "pv:run-finished";
/** The display units were changed. Detail: the chosen units ({pressure, flow, angle}). */
export const UNITS_CHANGED = "pv:units";
/** A flow map was stored or deleted. Detail: {from: the panel that did it, ...the map}. */
export const FLOWMAPS_CHANGED = "pv:flowmaps-changed";
/** A measured log was stored or deleted. Detail: the log, or {deleted: its id}. */
export const MEASUREMENTS_CHANGED = "pv:measurements-changed";

const NAMES = new Set([
  AUTH_REQUIRED,
  RUN_STARTED,
  RUN_FINISHED,
  UNITS_CHANGED,
  FLOWMAPS_CHANGED,
  MEASUREMENTS_CHANGED,
]);

function known(name) {
  if (!NAMES.has(name)) throw new Error(`not a dashboard event: ${name}`);
  return name;
}

/**
 * Tell every panel: dispatch the event `name` (one of the constants above) with `detail`.
 * @param {string} name
 * @param {unknown} [detail]
 */
export function emit(name, detail) {
  document.dispatchEvent(new CustomEvent(known(name), { detail }));
}

/**
 * Call `handler(detail)` on every event `name` (one of the constants above).
 * @param {string} name
 * @param {(detail: any) => void} handler
 */
export function on(name, handler) {
  document.addEventListener(known(name), (e) => handler(/** @type {CustomEvent} */ (e).detail));
}
