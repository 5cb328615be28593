// Small DOM and formatting helpers shared by the page's modules.

/**
 * Create an element: h("button", {type: "button", onclick: fn, class: "x"}, "text", child).
 * Attributes whose value is null, undefined or false are left out; true sets an empty attribute.
 */
export function h(tag, attrs = {}, ...children) {
  const element = document.createElement(tag);
  for (const [name, value] of Object.entries(attrs)) {
    if (value === null || value === undefined || value === false) continue;
    if (name.startsWith("on") && typeof value === "function") {
      element.addEventListener(name.slice(2), value);
    } else if (name === "dataset") {
      Object.assign(element.dataset, value);
    } else {
      element.setAttribute(name, value === true ? "" : String(value));
    }
  }
  append(element, children);
  return element;
}

function append(element, children) {
  for (const child of children.flat(Infinity)) {
    if (child === null || child === undefined || child === false) continue;
    element.append(child instanceof Node ? child : document.createTextNode(String(child)));
  }
}

const SVG = "http://www.w3.org/2000/svg";

/** Create an SVG element: svg("rect", {x: 0, width: 4}, child). */
export function svg(tag, attrs = {}, ...children) {
  const element = document.createElementNS(SVG, tag);
  for (const [name, value] of Object.entries(attrs)) element.setAttribute(name, String(value));
  for (const child of children) element.append(child);
  return element;
}

/** Replace an element's children. */
export function replace(element, ...children) {
  element.replaceChildren();
  append(element, children);
  return element;
}

/** A number with `digits` decimals, or an em dash when it is unknown. */
export function fmt(value, digits = 1) {
  return typeof value === "number" && Number.isFinite(value) ? value.toFixed(digits) : "—";
}

/** An ISO timestamp as local date and time (or the text itself when it does not parse). */
export function when(iso) {
  if (!iso) return "—";
  const date = new Date(iso);
  if (Number.isNaN(date.getTime())) return iso;
  return date.toLocaleString(undefined, {
    year: "numeric", month: "short", day: "numeric", hour: "2-digit", minute: "2-digit",
  });
}

/** Absolute file paths in a message shortened to the file name: the reason fits on a tile. */
export function shortPaths(text) {
  return (text || "").replace(/(?:\/[^\s/:]+){3,}\/([^\s/:]+)/g, "$1");
}

/** "row 1 · pillar 2" for a camera. */
export function place(row, col) {
  return row && col ? `row ${row} · pillar ${col}` : "not in booth.toml";
}

let announcer = null;

/** Say something to screen-reader users (polite live region). */
export function announce(text) {
  announcer ??= document.getElementById("announcer");
  if (!announcer) return;
  announcer.textContent = "";
  // a new text node in a later frame makes screen readers read repeated messages too
  requestAnimationFrame(() => { announcer.textContent = text; });
}

/** Resolve after `ms` milliseconds, or at once when `signal` aborts. */
export function sleep(ms, signal) {
  return new Promise((resolve) => {
    const timer = setTimeout(resolve, ms);
    signal?.addEventListener("abort", () => { clearTimeout(timer); resolve(); }, { once: true });
  });
}
