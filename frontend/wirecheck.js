// Frames against the wire schema (frontend/wire.js, generated from backend/wire.py).
//
// - frameMismatch(frame): what a frame has that the schema does not define, or lacks that it
//   requires: a console and a service of different versions (a cached page after an upgrade).
// - watched(frame): with `?wirecheck=1` in the page's address, the frame wrapped so that reading
//   a field the schema does not define is recorded in `window.csrUnknownFields` (the browser tests
//   open the console so and check that every field the panels read exists).

import { FIELDS, NESTED, REQUIRED } from "./wire.js";

export const WIRE_CHECK = new URLSearchParams(location.search).get("wirecheck") === "1";

/** ["unknown field x", "missing field y", ...] of a frame and its nested objects; [] when it fits. */
export function frameMismatch(frame, type = "Snapshot") {
  if (frame === null || typeof frame !== "object") return [`${type}: not an object`];
  const known = new Set(FIELDS[type]);
  const out = [];
  for (const key of Object.keys(frame)) if (!known.has(key)) out.push(`unknown field ${type}.${key}`);
  for (const key of REQUIRED[type]) if (!(key in frame)) out.push(`missing field ${type}.${key}`);
  if (type === "Snapshot") {
    for (const [key, inner] of Object.entries(NESTED)) {
      const value = frame[key];
      for (const item of Array.isArray(value) ? value : value == null ? [] : [value]) {
        out.push(...frameMismatch(item, inner));
      }
    }
  }
  return out;
}

function watch(obj, type) {
  const known = new Set(FIELDS[type]);
  const unknown = (window.csrUnknownFields ||= []);
  return new Proxy(obj, {
    get(target, key, receiver) {
      if (typeof key === "string" && !known.has(key) && !(key in Object.prototype) && key !== "toJSON") {
        if (!unknown.includes(`${type}.${key}`)) unknown.push(`${type}.${key}`);
      }
      return Reflect.get(target, key, receiver);
    },
  });
}

/** The frame itself, or (with `?wirecheck=1`) a read-watched copy of it; see the module comment. */
export function watched(frame) {
  if (!WIRE_CHECK) return frame;
  const out = { ...frame };
  for (const [key, inner] of Object.entries(NESTED)) {
    const value = out[key];
    if (Array.isArray(value)) out[key] = value.map((item) => watch(item, inner));
    else if (value && typeof value === "object") out[key] = watch(value, inner);
  }
  return watch(out, "Snapshot");
}
