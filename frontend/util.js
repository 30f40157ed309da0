// Small helpers: DOM building, units at the edge (degrees and millimetres), formatting.

export const DEG = 180 / Math.PI;
export const RAD = Math.PI / 180;
export const deg = (rad) => rad * DEG;
export const rad = (d) => d * RAD;
export const mm = (m) => m * 1000;
export const m = (millimetres) => millimetres / 1000;

export const $ = (sel, root = document) => root.querySelector(sel);
export const $$ = (sel, root = document) => Array.from(root.querySelectorAll(sel));

/** h("div.cls#id", {attr: v, onclick: fn}, children...) */
export function h(tag, attrs = {}, ...children) {
  const [, name, rest] = tag.match(/^([a-z0-9]+)(.*)$/i);
  const el = document.createElement(name);
  for (const part of rest.match(/[.#][\w-]+/g) || []) {
    if (part[0] === ".") el.classList.add(part.slice(1));
    else el.id = part.slice(1);
  }
  for (const [k, v] of Object.entries(attrs || {})) {
    if (v === undefined || v === null || v === false) continue;
    if (k.startsWith("on") && typeof v === "function") el.addEventListener(k.slice(2), v);
    else if (k === "dataset") Object.assign(el.dataset, v);
    else if (k === "text") el.textContent = v;
    else if (v === true) el.setAttribute(k, "");
    else el.setAttribute(k, v);
  }
  for (const c of children.flat()) {
    if (c === null || c === undefined || c === false) continue;
    el.append(c instanceof Node ? c : document.createTextNode(String(c)));
  }
  return el;
}

/**
 * Write an element's text, class or attribute only when it differs: the page then lays out and
 * repaints only for what changed, not for each telemetry frame (20 a second) rewriting the same.
 */
export function setText(el, text) {
  if (el.textContent !== text) el.textContent = text;
}

export function setClass(el, className) {
  if (el.className !== className) el.className = className;
}

export function setAttr(el, name, value) {
  if (el.getAttribute(name) !== value) el.setAttribute(name, value);
}

export function setStyle(el, property, value) {
  if (el.style[property] !== value) el.style[property] = value;
}

export function fmt(v, digits = 1) {
  return v === null || v === undefined || !Number.isFinite(v) ? "–" : v.toFixed(digits);
}

export function fmtTime(epochSeconds) {
  if (!epochSeconds) return "–";
  const d = new Date(epochSeconds * 1000);
  return d.toLocaleTimeString([], { hour12: false });
}

export function fmtBytes(n) {
  if (n < 1024) return `${n} B`;
  if (n < 1024 * 1024) return `${(n / 1024).toFixed(1)} kB`;
  return `${(n / 1024 / 1024).toFixed(1)} MB`;
}

/** Parse a number input; NaN when empty or invalid. */
export function num(input) {
  const v = parseFloat(String(input.value).replace(",", "."));
  return Number.isFinite(v) ? v : NaN;
}

/** Run an async action from a button: disables it meanwhile, reports errors through onError. */
export async function busy(button, fn, onError) {
  if (button) button.disabled = true;
  try {
    return await fn();
  } catch (e) {
    if (onError) onError(e);
    else throw e;
  } finally {
    if (button) button.disabled = false;
  }
}

/**
 * The rate (Hz) of a stream of items from their own time stamps (s), not from when they arrive:
 * a page whose main thread was blocked (software WebGL compiling shaders, a long layout) gets the
 * frames of that time in one burst, which keeps their stamps. Counted over windows of `window` s;
 * a stamp going back (a restarted clock) or a gap of ten windows starts a new window.
 */
export class StampRate {
  constructor(window = 1.0) {
    this.window = window;
    this.hz = 0;
    this._start = null;
    this._count = 0;
  }

  /** Count one item stamped `stamp` (s); `hz` is then the rate of the last full window. */
  add(stamp) {
    if (this._start === null || stamp < this._start || stamp - this._start > 10 * this.window) {
      this._start = stamp;
      this._count = 0;
      return;
    }
    this._count += 1;
    const span = stamp - this._start;
    if (span >= this.window) {
      this.hz = this._count / span;
      this._start = stamp;
      this._count = 0;
    }
  }
}
