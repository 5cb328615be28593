// Is the session's co-observation graph connected? Cameras are nodes; two cameras that saw the
// cube's three faces at the same position share an edge (DESIGN.md, pipeline step 5). The
// calibration can place every camera only when the cameras with observations form one component.

/** Whether a camera's part of a capture is a usable observation. */
export function observed(camera) {
  if (!camera.ok) return false;
  if (camera.three_faces === true) return true;
  // a summary level without the face check says only whether the cube was seen
  return camera.three_faces === null || camera.three_faces === undefined ? camera.cube_seen !== false : false;
}

/**
 * `serials`: every booth camera; `positions`: [{name, cameras: [{serial, ok, three_faces, ...}]}].
 * Returns {connected, components: [[serial...]], unseen: [serial...], observations: {serial: n}}.
 */
export function coObservation(serials, positions) {
  const parent = new Map(serials.map((s) => [s, s]));
  const find = (s) => {
    while (parent.get(s) !== s) {
      parent.set(s, parent.get(parent.get(s)));
      s = parent.get(s);
    }
    return s;
  };
  const observations = Object.fromEntries(serials.map((s) => [s, 0]));
  for (const position of positions) {
    const seen = position.cameras.filter(observed).map((c) => c.serial).filter((s) => parent.has(s));
    for (const serial of seen) observations[serial] += 1;
    for (const serial of seen.slice(1)) parent.set(find(serial), find(seen[0]));
  }
  const withObservations = serials.filter((s) => observations[s] > 0);
  const groups = new Map();
  for (const serial of withObservations) {
    const root = find(serial);
    if (!groups.has(root)) groups.set(root, []);
    groups.get(root).push(serial);
  }
  const components = [...groups.values()].sort((a, b) => b.length - a.length);
  return {
    connected: components.length === 1 && components[0].length >= 2,
    components,
    unseen: serials.filter((s) => observations[s] === 0),
    observations,
  };
}
