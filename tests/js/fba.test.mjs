// fba.js against every test vector and against our Python decoder on streams from real
// tracking (fixtures written by tests/js/test_node.py: FACETRACK_JS_FIXTURES).
import { test } from "node:test";
import assert from "node:assert/strict";
import fs from "node:fs";
import path from "node:path";
import { decode, decodePartial, FbaError, FbaStreamDecoder, formatFrame, formatFrames, hexBytes }
  from "../../service/web/static/fba.js";

const dataDir = process.env.FACETRACK_DATA_DIR || path.resolve("../shared/data");
const vectors = path.join(dataDir, "mpeg4", "fba_test_vectors");
const fixtures = process.env.FACETRACK_JS_FIXTURES;
const names = fs.readdirSync(vectors).filter((f) => f.endsWith(".fba")).sort();

test("there are test vectors", () => assert.ok(names.length >= 7, `${names.length} vectors`));

for (const name of names) {
  test(`test vector ${name} decodes exactly`, () => {
    const expected = fs.readFileSync(path.join(vectors, name.replace(/\.fba$/, ".expected.txt")), "utf8");
    const got = formatFrames(decode(fs.readFileSync(path.join(vectors, name))));
    assert.equal(got, expected);
  });
}

test("a truncated stream is an FbaError with the frames before the damage", () => {
  const data = fs.readFileSync(path.join(vectors, "synth_ll_q3_intra7.fba"));
  const whole = decode(data);
  const { frames, error } = decodePartial(data.subarray(0, Math.floor(data.length / 2)));
  assert.ok(error instanceof FbaError);
  assert.match(error.message, /damaged in frame \d+/);
  assert.ok(frames.length > 0 && frames.length < whole.length);
  assert.deepEqual(frames.map(formatFrame), whole.slice(0, frames.length).map(formatFrame));
  assert.throws(() => decode(new Uint8Array([0, 0, 1, 0xb0, 0, 0])), /not an FBA stream/);
});

const realStreams = fixtures
  ? fs.readdirSync(fixtures).filter((f) => f.endsWith(".chunks.json")).map((f) => f.replace(".chunks.json", ""))
  : [];

test("fixtures from real tracking are present", () => {
  assert.ok(fixtures, "FACETRACK_JS_FIXTURES is not set (run through tests/js/test_node.py)");
  assert.ok(realStreams.length >= 2);
});

for (const name of realStreams) {
  const load = () => ({
    chunks: JSON.parse(fs.readFileSync(path.join(fixtures, `${name}.chunks.json`), "utf8")),
    expected: fs.readFileSync(path.join(fixtures, `${name}.expected.txt`), "utf8"),
    data: fs.readFileSync(path.join(fixtures, `${name}.fba`)),
  });

  test(`real stream ${name}: whole-stream decode equals the Python decoder`, () => {
    const { data, expected } = load();
    assert.equal(formatFrames(decode(data)), expected);
  });

  test(`real stream ${name}: chunk by chunk with each reply's tail (all planes of a chunk)`, () => {
    const { chunks, expected } = load();
    const lines = expected.trimEnd().split("\n");
    const dec = new FbaStreamDecoder();
    dec.push(hexBytes(chunks.header));
    const got = [];
    chunks.frames.forEach((f, k) => {
      if (f.hex) dec.push(hexBytes(f.hex));
      const planes = dec.nextAll({ tail: f.tail });
      assert.ok(planes.length >= 1 && planes.length <= 2, `chunk ${k}: ${planes.length} planes`);
      // `intra` tells whether the chunk starts with an intra plane (a splice point); a repeat
      // plane before it may be P while the frame itself had to be coded intra
      assert.equal(planes[0].is_intra, f.intra, `chunk ${k}`);
      got.push(...planes.map(formatFrame));
    });
    dec.push(hexBytes(chunks.end));
    assert.ok(dec.atEnd());
    assert.deepEqual(got, lines);
    if (name.includes("gaps")) assert.ok(got.length > chunks.frames.length);
  });

  test(`real stream ${name}: a frame asked for too early is refused, not guessed`, () => {
    const { chunks } = load();
    const dec = new FbaStreamDecoder();
    dec.push(hexBytes(chunks.header));
    dec.push(hexBytes(chunks.frames[0].hex).subarray(0, 3));
    assert.throws(() => dec.next(), FbaError);
  });
}
