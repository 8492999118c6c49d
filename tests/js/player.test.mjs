// player.js against the Python FapPlayer (service/fap/player.py) on FAP frames from real
// tracking, and the projection against service/core/face.py project_points.
import { test } from "node:test";
import assert from "node:assert/strict";
import fs from "node:fs";
import path from "node:path";
import { FapPlayer } from "../../service/web/static/player.js";

const fixtures = process.env.FACETRACK_JS_FIXTURES;
const TOL = 1e-9; // float64, the same sums in another order

test("player.js animates like the Python FapPlayer", () => {
  assert.ok(fixtures, "FACETRACK_JS_FIXTURES is not set (run through tests/js/test_node.py)");
  const model = JSON.parse(fs.readFileSync(path.join(fixtures, "candide3.json"), "utf8"));
  const ref = JSON.parse(fs.readFileSync(path.join(fixtures, "player.json"), "utf8"));
  const player = new FapPlayer(model);
  assert.deepEqual(player.flipped, ref.flipped);
  for (const k of Object.keys(ref.fapu)) assert.ok(Math.abs(player.fapu[k] - ref.fapu[k]) < 1e-15, k);
  assert.ok(ref.cases.length >= 20);
  let moving = 0;
  for (const c of ref.cases) {
    const v = player.animate(c.faps);
    let maxErr = 0, maxMove = 0;
    c.vertices.forEach((row, i) => row.forEach((x, a) => {
      maxErr = Math.max(maxErr, Math.abs(v[3 * i + a] - x));
      maxMove = Math.max(maxMove, Math.abs(x - model.vertices[i][a]));
    }));
    assert.ok(maxErr < TOL, `vertex error ${maxErr}`);
    if (maxMove > 0.01) moving += 1;
    const rot = player.rotation(c.faps);
    rot.forEach((r, k) => assert.ok(Math.abs(r - c.rotation[k]) < 1e-12));
    const [, , , tx, ty, s] = c.pose;
    const { xy } = player.project(v, rot, tx, ty, s);
    c.points.forEach(([x, y], i) => {
      assert.ok(Math.abs(xy[2 * i] - x) < 1e-6 && Math.abs(xy[2 * i + 1] - y) < 1e-6, `point ${i}`);
    });
  }
  // real tracking moves the face (the comparison is not of neutral faces only)
  assert.ok(moving >= ref.cases.length / 2, `${moving} of ${ref.cases.length} frames move the mesh`);
});
