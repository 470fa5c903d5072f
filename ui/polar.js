// The AHA 17-segment bullseye of polar_map.json as SVG, and where each
// segment lies in CTA space. The layout and the ray geometry are those of
// src/fusion/polar_map.rs: viewed from the apex, anterior up, septum left;
// angles counter-clockwise from the right; cap (17) below rho 0.25, apical
// ring to 0.5, mid to 0.75, basal to 1.

const SVG = "http://www.w3.org/2000/svg";
const CAP_RHO = 0.25;

/// [rho range, theta range (degrees)] of each segment, index = id − 1.
export function segmentShape(id) {
  if (id === 17) return { rho: [0, CAP_RHO], theta: [0, 360] };
  if (id >= 13) {
    // 13 anterior (45–135), 14 septal, 15 inferior, 16 lateral (315–45)
    const start = 45 + (id - 13) * 90;
    return { rho: [CAP_RHO, 0.5], theta: [start, start + 90] };
  }
  const sector = ((id - 1) % 6) + 1; // 1 anterior (60–120) … 6 anterolateral (0–60, drawn 360–420)
  const start = sector * 60;
  return { rho: id <= 6 ? [0.75, 1] : [0.5, 0.75], theta: [start, start + 60] };
}

function polarPoint(cx, cy, radius, rho, thetaDeg) {
  const t = (thetaDeg * Math.PI) / 180;
  return [cx + radius * rho * Math.cos(t), cy - radius * rho * Math.sin(t)];
}

function wedgePath(cx, cy, radius, { rho, theta }) {
  if (rho[0] === 0) return `M ${cx - radius * rho[1]} ${cy} a ${radius * rho[1]} ${radius * rho[1]} 0 1 0 ${2 * radius * rho[1]} 0 a ${radius * rho[1]} ${radius * rho[1]} 0 1 0 ${-2 * radius * rho[1]} 0 Z`;
  const [a0, a1] = theta;
  const large = a1 - a0 > 180 ? 1 : 0;
  const p = (r, a) => polarPoint(cx, cy, radius, r, a).map((v) => v.toFixed(2)).join(" ");
  // outer arc counter-clockwise on screen (sweep 0), inner arc back
  return `M ${p(rho[1], a0)} A ${radius * rho[1]} ${radius * rho[1]} 0 ${large} 0 ${p(rho[1], a1)} L ${p(rho[0], a1)} A ${radius * rho[0]} ${radius * rho[0]} 0 ${large} 1 ${p(rho[0], a0)} Z`;
}

/// Colour of a percentage of the best segment: dark red → yellow → white (as the overlay's warm map).
export function uptakeColour(percent) {
  if (percent === null || percent === undefined) return "#8a8a8a"; // no data: grey, black label still readable
  const f = Math.max(0, Math.min(1, percent / 100));
  const r = Math.round(120 + 135 * Math.min(1, f * 1.6));
  const g = Math.round(255 * Math.max(0, (f - 0.35) / 0.65));
  const b = Math.round(200 * Math.max(0, (f - 0.8) / 0.2));
  return `rgb(${r}, ${g}, ${b})`;
}

/// Draws the bullseye into `svg`; `onPick(segment)` on click or Enter/Space.
export function drawPolarMap(svg, polar, onPick) {
  while (svg.firstChild) svg.removeChild(svg.firstChild);
  const size = 300;
  const cx = size / 2;
  const cy = size / 2;
  const radius = 120;
  svg.setAttribute("viewBox", `0 0 ${size} ${size}`);
  for (const seg of polar.segments) {
    const shape = segmentShape(seg.id);
    const path = document.createElementNS(SVG, "path");
    path.setAttribute("d", wedgePath(cx, cy, radius, shape));
    path.setAttribute("fill", uptakeColour(seg.percent_of_max));
    path.setAttribute("class", `segment territory-${seg.territory}`);
    path.setAttribute("tabindex", "0");
    path.setAttribute("role", "button");
    path.dataset.segment = String(seg.id);
    const pct = seg.percent_of_max === null ? "no data" : `${seg.percent_of_max.toFixed(0)} % of max`;
    path.setAttribute("aria-label", `Segment ${seg.id}, ${seg.name}, ${seg.territory}: ${pct}. Move the crosshair there.`);
    const title = document.createElementNS(SVG, "title");
    title.textContent = `${seg.id} ${seg.name} (${seg.territory}): ${pct}`;
    path.appendChild(title);
    const pick = () => onPick(seg);
    path.addEventListener("click", pick);
    path.addEventListener("keydown", (e) => {
      if (e.key === "Enter" || e.key === " ") {
        e.preventDefault();
        pick();
      }
    });
    svg.appendChild(path);
    const mid = seg.id === 17 ? [cx, cy] : polarPoint(cx, cy, radius, (shape.rho[0] + shape.rho[1]) / 2, (shape.theta[0] + shape.theta[1]) / 2);
    const label = document.createElementNS(SVG, "text");
    label.setAttribute("x", mid[0].toFixed(1));
    label.setAttribute("y", (mid[1] + 4).toFixed(1));
    label.setAttribute("class", "segment-label");
    label.setAttribute("aria-hidden", "true");
    label.textContent = String(seg.id);
    svg.appendChild(label);
  }
  // territory names outside the rim, where each territory's basal segments are
  for (const [name, theta] of [["LAD", 120], ["RCA", 240], ["LCX", 0]]) {
    const [x, y] = polarPoint(cx, cy, radius, 1.12, theta);
    const t = document.createElementNS(SVG, "text");
    t.setAttribute("x", x.toFixed(1));
    t.setAttribute("y", (y + 5).toFixed(1));
    t.setAttribute("class", `territory-label territory-${name}`);
    t.textContent = name;
    svg.appendChild(t);
  }
}

const sub = (a, b) => [a[0] - b[0], a[1] - b[1], a[2] - b[2]];
const add = (a, b) => [a[0] + b[0], a[1] + b[1], a[2] + b[2]];
const scale = (a, s) => [a[0] * s, a[1] * s, a[2] * s];
const dot = (a, b) => a[0] * b[0] + a[1] * b[1] + a[2] * b[2];
const cross = (a, b) => [a[1] * b[2] - a[2] * b[1], a[2] * b[0] - a[0] * b[2], a[0] * b[1] - a[1] * b[0]];
const norm = (a) => Math.sqrt(dot(a, a));
const unit = (a) => scale(a, 1 / norm(a));

/// The ray (origin, direction; CTA LPS mm) polar_map.rs samples at bullseye (rho, theta).
export function segmentRay(polar, rho, thetaDeg) {
  const f = polar.frame;
  const capFraction = polar.options.apical_cap_fraction;
  const axis = sub(f.apex, f.base);
  const length = norm(axis);
  const u = unit(axis);
  const perp = (p) => {
    const r = sub(p, f.base);
    return sub(r, scale(u, dot(r, u)));
  };
  const anterior = unit(perp(f.anterior_rv_insertion));
  const w = cross(u, anterior);
  const side = Math.sign(dot(unit(perp(f.inferior_rv_insertion)), w)) || 1;
  const septalTurn = scale(w, side);
  const t = ((thetaDeg - 120) * Math.PI) / 180;
  const radial = add(scale(anterior, Math.cos(t)), scale(septalTurn, Math.sin(t)));
  if (rho < CAP_RHO) {
    const phi = (Math.PI / 2) * (rho / CAP_RHO);
    return { origin: sub(f.apex, scale(u, capFraction * length)), direction: add(scale(u, Math.cos(phi)), scale(radial, Math.sin(phi))) };
  }
  const g = capFraction + ((rho - CAP_RHO) / (1 - CAP_RHO)) * (1 - capFraction);
  return { origin: sub(f.apex, scale(u, g * length)), direction: radial };
}

/// Where to put the crosshair for a segment: on its central ray, at the
/// epicardial point nearest the ray (from the CTA LV surface), moved 4 mm
/// inwards to the mid-wall; without a surface, 20 mm along the ray.
export function segmentTarget(polar, id, surfaceLps) {
  const shape = segmentShape(id);
  const rho = id === 17 ? 0 : (shape.rho[0] + shape.rho[1]) / 2;
  const theta = (shape.theta[0] + shape.theta[1]) / 2;
  const { origin, direction } = segmentRay(polar, rho, theta);
  let best = null;
  let bestDistance = Infinity;
  for (const p of surfaceLps || []) {
    const r = sub(p, origin);
    const along = dot(r, direction);
    if (along <= 0) continue;
    const off = norm(sub(r, scale(direction, along)));
    if (off < bestDistance) {
      bestDistance = off;
      best = along;
    }
  }
  const distance = best === null || bestDistance > 10 ? 20 : Math.max(0, best - 4);
  return add(origin, scale(direction, distance));
}
