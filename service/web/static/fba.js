// MPEG-4 FBA (face and body animation) bitstream decoder, predictive mode: an ES module for
// browsers and node. A port of the decoder of service/fap/fba.py and service/fap/arith.py
// (docs/mpeg4_fba.md of the research notes), bit for bit: 16-bit arithmetic-decoder
// look-ahead through the 22-zero stuffing filter, 14-bit rewind after each segment, optional
// plane start codes, the reference decoder's default min/max tables and quirks; BAP data is
// parsed and skipped.
//
//   decode(bytes)            -> frames of a complete stream (throws FbaError)
//   new FbaStreamDecoder()   -> push(chunk) as binary messages arrive, next({tail}) per frame
//   formatFrame(frame)       -> one line of the test vectors' *.expected.txt format

export const FBA_OBJECT_START_CODE = 0x000001ba;
export const FBA_OBJECT_PLANE_START_CODE = 0x000001bb;
export const FBA_OBJECT_END_CODE = 0x000001b1;
const OLD_START_CODE = 0x00000101;
const OLD_PLANE_START_CODE = 0x00000103;

const TOP = 65535;
const Q1 = 16384;
const Q2 = 32768;
const Q3 = 49152;
const MAX_FREQ = 16383;
const MAX_ZEROS = 22;
const REWIND_BITS = 14;

const RANGE_DELTA = 60;
const DEFAULT_FRAME_RATE = 25.0;
const FAP_MASK = 1;
const BAP_MASK = 2;
const N_FAPS = 68;
const N_BAPS = 296;

// Quantiser step QP of FAP 1..68 (index 0..67).
const QP = [
  1, 1, 4, 2, 2, 2, 2, 2, 2, 2, 2, 2, 2, 1, 1, 1, 1, 1, 1, 1, 1, 1, 128, 128, 128, 128, 1, 1,
  1, 1, 2, 2, 2, 2, 2, 2, 1, 1, 2, 2, 2, 2, 1, 1, 1, 1, 512, 170, 170, 170, 2, 2, 2, 2, 2, 2,
  2, 2, 2, 2, 1, 1, 1, 1, 1, 1, 1, 1,
];
// FAP groups 1..10 (first FAP of each), 0-based start indices plus the end.
const GROUP_START = [0, 2, 18, 30, 38, 42, 47, 50, 60, 64, 68];
// Left/right FAP pairs (mask type 2: an uncoded partner takes the coded side's value).
const LR_PAIRS = [
  [6, 7], [8, 9], [10, 11], [12, 13], [19, 20], [21, 22], [23, 24], [25, 26], [27, 28],
  [29, 30], [31, 32], [33, 34], [35, 36], [37, 38], [39, 40], [41, 42], [53, 54], [55, 56],
  [57, 58], [59, 60], [61, 62], [65, 66], [67, 68],
];
const PARTNER = new Map();
for (const [a, b] of LR_PAIRS) {
  PARTNER.set(a, b);
  PARTNER.set(b, a);
}
const GROUP_OF = [];
for (let g = 0; g < 10; g++) for (let i = GROUP_START[g]; i < GROUP_START[g + 1]; i++) GROUP_OF[i] = g;

// Default intra / inter ranges as 5-bit new_max values, FAP 3..68.
const DEFAULT_I_V = [
  18, 10, 31, 10, 10, 10, 10, 31, 31, 10, 10, 10, 18, 18, 18, 7,
  18, 18, 10, 10, 20, 20, 15, 15, 10, 10, 7, 7,
  15, 15, 15, 15, 15, 15, 15, 15,
  15, 15, 10, 10,
  18, 18, 18, 18, 18,
  31, 31, 31,
  10, 31, 10, 10, 10, 10, 31, 31, 10, 10,
  9, 9, 12, 15,
  15, 15, 15, 15,
];
const DEFAULT_P_V = [
  6, 3, 10, 3, 3, 3, 3, 10, 10, 3, 3, 3, 6, 6, 6, 3,
  10, 10, 4, 4, 7, 7, 5, 5, 3, 3, 2, 2,
  6, 6, 6, 6, 6, 6, 5, 5,
  5, 5, 3, 3,
  7, 7, 7, 7, 7,
  10, 10, 10,
  3, 10, 3, 3, 3, 3, 10, 10, 3, 3,
  2, 2, 3, 3,
  4, 4, 5, 5,
];
// Viseme (0-2) and expression (3-6) parameters; blend and intensities scale with fap_quant.
const VE_MAX = [14, 14, 63, 6, 63, 6, 63];
const VE_SCALED = new Set([2, 4, 6]);

const range = (a, b) => Array.from({ length: b - a }, (_, k) => a + k);
const BAP_GROUPS = [
  [1, 2, 3], [4, 6, 10, 14], [5, 7, 11, 15], [8, 12, 16, 18, 20, 22], [9, 13, 17, 19, 21, 23],
  [32, 34, 36, 38, 42], [33, 35, 37, 39, 43], [24, 26, 28, 30, 40, 44, 46],
  [25, 27, 29, 31, 41, 45, 47], [48, 49, 50, 60, 61, 62, 87, 88, 89, 114, 115, 116],
  [54, 55, 56, 72, 73, 74, 99, 100, 101, 108, 109, 110, 120, 121, 122],
  [57, 58, 59, 66, 67, 68, 81, 82, 83, 93, 94, 95, 105, 106, 107, 117, 118, 119],
  [63, 64, 65, 69, 70, 71, 75, 76, 77, 90, 91, 92, 102, 103, 104, 111, 112, 113],
  [51, 52, 53, 78, 79, 80, 84, 85, 86, 96, 97, 98],
  [125, 131, 133, 137, 143, 145, 149, 155, 157, 161, 167, 169, 171, 173, 177, 179],
  [126, 132, 134, 138, 144, 146, 150, 156, 158, 162, 168, 170, 172, 174, 178, 180],
  [123, 127, 129, 135, 139, 141, 147, 151, 153, 159, 163, 165, 175],
  [124, 128, 130, 136, 140, 142, 148, 152, 154, 160, 164, 166, 176],
  range(181, 187), range(187, 209), range(209, 231), range(231, 253), range(253, 275),
  range(275, 297),
];
const BAP_PRED_SCALE = [
  0, 1, 2, 3, 5, 7, 9, 11, 14, 17, 20, 23, 27, 31, 35, 39,
  43, 47, 52, 57, 62, 67, 72, 77, 82, 88, 94, 100, 106, 113, 120, 127,
];

/** A truncated or corrupt stream; `frames` holds the frames decoded before the damage. */
export class FbaError extends Error {
  constructor(message, frames = [], bitOffset = -1) {
    super(message);
    this.name = "FbaError";
    this.frames = frames;
    this.bitOffset = bitOffset;
  }
}

class StreamError extends Error {}

const scaler = (q) => (q !== 0 ? q : 1);
const rangeFromV = (v, q) => Math.floor((v * RANGE_DELTA) / scaler(q));
const dequant = (q, step) => (step !== 0 ? q * step : q);

// ------------------------------------------------------------------ bits and arithmetic coder

class BitReader {
  constructor(bytes) {
    this.setData(bytes);
    this.pos = 0;
  }

  setData(bytes) {
    this.data = bytes;
    this.nBits = bytes.length * 8;
  }

  bit() {
    if (this.pos >= this.nBits) throw new StreamError(`unexpected end of data at bit ${this.pos}`);
    const p = this.pos++;
    return (this.data[p >> 3] >> (7 - (p & 7))) & 1;
  }

  read(n) {
    if (this.pos + n > this.nBits) {
      throw new StreamError(
        `unexpected end of data at bit ${this.nBits} (wanted ${n} bits at bit ${this.pos})`,
      );
    }
    let v = 0;
    for (let k = 0; k < n; k++) {
      const p = this.pos++;
      v = v * 2 + ((this.data[p >> 3] >> (7 - (p & 7))) & 1);
    }
    return v;
  }

  /** The 32 bits after the stuffing before a start code, or null at the end (pos unchanged). */
  peekAligned() {
    const start = (Math.floor(this.pos / 8) + 1) * 8;
    if (start + 32 > this.nBits) return null;
    const b = start >> 3;
    const d = this.data;
    return ((d[b] << 24) >>> 0) + (d[b + 1] << 16) + (d[b + 2] << 8) + d[b + 3];
  }

  skipStuffing() {
    this.pos = (Math.floor(this.pos / 8) + 1) * 8;
  }
}

class AdaptiveModel {
  constructor(n) {
    if (n < 1) throw new StreamError(`alphabet size must be at least 1, got ${n}`);
    this.n = n;
    this.freq = new Int32Array(n).fill(1);
    this.cumul = new Int32Array(n + 1); // decreasing; cumul[0] is the total
    for (let k = 0; k <= n; k++) this.cumul[k] = n - k;
  }

  find(cum) {
    // the symbol s with cumul[s + 1] <= cum < cumul[s] (binary search on a decreasing array)
    let lo = 0;
    let hi = this.n; // cumul[lo] > cum >= cumul[hi]
    while (hi - lo > 1) {
      const mid = (lo + hi) >> 1;
      if (this.cumul[mid] > cum) lo = mid;
      else hi = mid;
    }
    return lo;
  }

  update(s) {
    const { freq, cumul, n } = this;
    if (cumul[0] === MAX_FREQ) {
      let sum = 0;
      for (let k = n - 1; k >= 0; k--) {
        freq[k] = (freq[k] + 1) >> 1;
        sum += freq[k];
        cumul[k] = sum;
      }
      cumul[n] = 0;
    }
    freq[s] += 1;
    for (let k = 0; k <= s; k++) cumul[k] += 1;
  }
}

class ArithDecoder {
  constructor(reader) {
    this.reader = reader;
    this.low = 0;
    this.high = TOP;
    this.code = 0;
    this.zeroRun = 0;
  }

  _bit() {
    let b = this.reader.bit();
    if (this.zeroRun === MAX_ZEROS) {
      if (b === 0) {
        throw new StreamError(
          `zero-run stuffing error at bit ${this.reader.pos - 1}: ` +
            `${MAX_ZEROS} zeros not followed by a stuffing '1'`,
        );
      }
      b = this.reader.bit();
      this.zeroRun = b === 0 ? 1 : 0;
      return b;
    }
    this.zeroRun = b === 0 ? this.zeroRun + 1 : 0;
    return b;
  }

  reset() {
    this.zeroRun = 0;
    this.low = 0;
    this.high = TOP;
    let code = 0;
    for (let k = 0; k < 16; k++) code = 2 * code + this._bit();
    this.code = code;
  }

  endSegment() {
    this.reader.pos -= REWIND_BITS;
  }

  _cum(total) {
    const length = this.high - this.low + 1;
    const cum = Math.floor(((this.code - this.low + 1) * total - 1) / length);
    if (!(cum >= 0 && cum < total)) {
      throw new StreamError(`corrupt arithmetic-coded data before bit ${this.reader.pos}`);
    }
    return cum;
  }

  _narrow(cHigh, cLow, total) {
    const length = this.high - this.low + 1;
    this.high = this.low - 1 + Math.floor((length * cHigh) / total);
    this.low = this.low + Math.floor((length * cLow) / total);
    for (;;) {
      if (this.high < Q2) {
        // nothing to subtract
      } else if (this.low >= Q2) {
        this.code -= Q2;
        this.low -= Q2;
        this.high -= Q2;
      } else if (this.low >= Q1 && this.high < Q3) {
        this.code -= Q1;
        this.low -= Q1;
        this.high -= Q1;
      } else {
        break;
      }
      this.low *= 2;
      this.high = 2 * this.high + 1;
      this.code = 2 * this.code + this._bit();
    }
  }

  decodeUniform(n) {
    const cum = this._cum(n);
    const s = n - cum - 1;
    this._narrow(n - s, n - s - 1, n);
    return s;
  }

  decodeAdaptive(model) {
    const total = model.cumul[0];
    const cum = this._cum(total);
    const s = model.find(cum);
    this._narrow(model.cumul[s], model.cumul[s + 1], total);
    model.update(s);
    return s;
  }
}

// ------------------------------------------------------------------ decoder state

class FapState {
  constructor() {
    this.fapQuant = 0;
    this.mask = new Array(N_FAPS).fill(false);
    this.maskTypes = new Array(10).fill(0);
    this.iMax = new Array(N_FAPS).fill(0);
    this.iMin = new Array(N_FAPS).fill(0);
    this.pMax = new Array(N_FAPS).fill(0);
    this.pMin = new Array(N_FAPS).fill(0);
    this.veIMax = VE_MAX.slice();
    this.veIMin = new Array(7).fill(0);
    this.vePMax = VE_MAX.slice();
    this.vePMin = VE_MAX.map((m) => -m);
    this.prev = new Array(N_FAPS).fill(0);
    this.vePrev = new Array(7).fill(0);
    this.models = new Array(N_FAPS).fill(null);
    this.veModels = new Array(7).fill(null);
    this.frameRate = 0;
    this.seconds = 0;
    this.realFrameRate = DEFAULT_FRAME_RATE;
    this.isTimeCode = 0;
    this.timeCodeMs = 0;
    this.nextPts = 0.0;
    this.codingType = 0;
    this.nIntra = 0;
    this.initFace = 0;
    this.visemeDef = 0;
    this.expressionDef = 0;
  }

  setFrameRate(frameRate, seconds, frequencyOffset) {
    this.frameRate = frameRate;
    this.seconds = seconds;
    const rate = frameRate + seconds / 16;
    // the reference computes 1000/1001 in integer arithmetic: the rate becomes 0
    this.realFrameRate = frequencyOffset ? rate * 0 : rate;
  }

  beginIntraRanges(fapQuant) {
    this.fapQuant = fapQuant;
    if (this.iMax[3] === 0 && this.iMin[3] === 0) {
      if (fapQuant) {
        const b = Math.floor((63 + Math.floor(fapQuant / 2)) / fapQuant);
        for (const k of VE_SCALED) {
          this.veIMax[k] = b;
          this.vePMax[k] = b;
          this.vePMin[k] = -b;
        }
      }
      for (let i = 2; i < N_FAPS; i++) {
        this.iMax[i] = rangeFromV(DEFAULT_I_V[i - 2], fapQuant);
        this.iMin[i] = -this.iMax[i];
        this.pMax[i] = rangeFromV(DEFAULT_P_V[i - 2], fapQuant);
        this.pMin[i] = -this.pMax[i];
      }
    }
  }

  setMask(maskTypes, groupMasks) {
    for (let g = 0; g < 10; g++) {
      const t = maskTypes[g];
      this.maskTypes[g] = t;
      for (let j = 0, i = GROUP_START[g]; i < GROUP_START[g + 1]; i++, j++) {
        this.mask[i] = t === 1 || t === 2 ? Boolean(groupMasks[g][j]) : t === 3;
      }
    }
  }

  endIntraRanges() {
    const q = this.fapQuant;
    if (q) {
      const b = Math.floor((63 + Math.floor(q / 2)) / q);
      for (const k of VE_SCALED) {
        this.veIMax[k] = b;
        this.vePMax[k] = b;
        this.vePMin[k] = -b;
      }
    }
    if (this.mask[0]) {
      for (let k = 0; k < 3; k++) this.veModels[k] = new AdaptiveModel(this.vePMax[k] - this.vePMin[k] + 1);
    }
    if (this.mask[1]) {
      for (let k = 3; k < 7; k++) this.veModels[k] = new AdaptiveModel(this.vePMax[k] - this.vePMin[k] + 1);
    }
    for (let i = 2; i < N_FAPS; i++) {
      if (this.mask[i]) this.models[i] = new AdaptiveModel(this.pMax[i] - this.pMin[i] + 1);
    }
  }

  advancePts(nSkip) {
    const pts = this.isTimeCode ? this.timeCodeMs : Math.trunc(this.nextPts);
    const rate = this.realFrameRate;
    if (rate === 0) throw new StreamError("frame rate is 0 (frequency_offset quirk); cannot time frames");
    this.nextPts += ((nSkip + 1) * 1000.0) / rate;
    return pts;
  }

  frame(index, pts, isIntra, nBaps, nSkip) {
    const faps = new Map();
    for (let i = 2; i < N_FAPS; i++) if (this.mask[i]) faps.set(i + 1, this.prev[i]);
    const v = this.vePrev;
    return {
      index,
      pts_ms: pts,
      is_intra: isIntra,
      fap_quant: this.fapQuant,
      frame_rate: this.frameRate,
      mask_types: this.maskTypes.slice(),
      faps,
      viseme: this.mask[0]
        ? { select1: v[0], select2: v[1], blend: v[2], defbit: this.visemeDef }
        : null,
      expression: this.mask[1]
        ? {
            select1: v[3], intensity1: v[4], select2: v[5], intensity2: v[6],
            init_face: this.initFace, defbit: this.expressionDef,
          }
        : null,
      n_baps: nBaps,
      n_skip: nSkip,
    };
  }
}

class BapState {
  constructor() {
    this.mask = new Array(N_BAPS).fill(false);
    this.iMax = new Array(N_BAPS).fill(null);
    this.iMin = new Array(N_BAPS).fill(null);
    this.pMax = new Array(N_BAPS).fill(null);
    this.pMin = new Array(N_BAPS).fill(null);
    this.models = new Array(N_BAPS).fill(null);
    this.codingType = 0;
    this.bapQuant = 0;
    this.frameRate = 0;
    this.realFrameRate = DEFAULT_FRAME_RATE;
    this.isTimeCode = 0;
    this.timeCodeMs = 0;
    this.seenIntra = false;
  }
}

// ------------------------------------------------------------------ the decoder

class Decoder {
  constructor(bytes) {
    this.reader = new BitReader(bytes);
    this.ac = new ArithDecoder(this.reader);
    this.fap = new FapState();
    this.bap = new BapState();
    this.nFrames = 0;
  }

  startCode() {
    const r = this.reader;
    if (r.nBits < 32) throw new StreamError("stream is shorter than its 32-bit start code");
    const sc = r.read(32);
    if (sc !== FBA_OBJECT_START_CODE && sc !== OLD_START_CODE) {
      const hex = sc.toString(16).toUpperCase().padStart(8, "0");
      throw new StreamError(`not an FBA stream: starts with 0x${hex}, expected 0x000001BA`);
    }
  }

  atEnd() {
    return this.reader.peekAligned() === FBA_OBJECT_END_CODE;
  }

  skipFrames() {
    const r = this.reader;
    if (!r.bit()) return 0;
    let total = 0;
    for (;;) {
      const v = r.read(4);
      total += v;
      if (v !== 15) return total;
    }
  }

  frame() {
    const r = this.reader;
    const nxt = r.peekAligned();
    if (nxt === FBA_OBJECT_PLANE_START_CODE || nxt === OLD_PLANE_START_CODE) {
      r.skipStuffing();
      r.read(32);
    } else if (nxt !== null && nxt >>> 8 === 1) {
      throw new StreamError(`unexpected start code 0x${nxt.toString(16).toUpperCase().padStart(8, "0")} at bit ${r.pos}`);
    }
    const st = this.fap;
    const bst = this.bap;
    const isIntra = r.bit();
    const mask = r.read(2);
    if (mask === 0) throw new StreamError(`fba_object_mask is 0 (no FAPs, no BAPs) at bit ${r.pos - 2}`);
    let nSkip = 0;
    if (mask & FAP_MASK) {
      if (isIntra) {
        if (r.bit()) st.setFrameRate(r.read(8), r.read(4), r.bit());
        st.isTimeCode = r.bit();
        if (st.isTimeCode) {
          const h = r.read(5);
          const m = r.read(6);
          r.bit();
          const s = r.read(6);
          st.timeCodeMs = (3600 * h + 60 * m + s) * 1000;
        }
      }
      nSkip = this.skipFrames();
    } else {
      if (isIntra) {
        if (r.bit()) {
          bst.frameRate = r.read(8);
          r.read(4);
          r.bit();
          bst.realFrameRate = bst.frameRate;
        }
        bst.isTimeCode = r.bit();
        if (bst.isTimeCode) {
          const h = r.read(5);
          const m = r.read(6);
          r.bit();
          const s = r.read(6);
          bst.timeCodeMs = (3600 * h + 60 * m + s) * 1000;
        }
      }
      nSkip = this.skipFrames();
    }
    let pts = -1;
    if (mask & FAP_MASK) {
      if (isIntra) {
        this.intraFaps();
      } else {
        if (st.nIntra === 0) throw new StreamError("the first FAP frame of the stream is not intra");
        this.faps(false);
      }
      pts = st.advancePts(nSkip);
    }
    let nBaps = 0;
    if (mask & BAP_MASK) {
      nBaps = this.baps(Boolean(isIntra));
      if (!(mask & FAP_MASK)) {
        pts = bst.isTimeCode ? bst.timeCodeMs : Math.trunc(st.nextPts);
        if (bst.realFrameRate === 0) throw new StreamError("BAP frame rate is 0");
        st.nextPts += ((nSkip + 1) * 1000.0) / bst.realFrameRate;
      }
    }
    return st.frame(this.nFrames++, pts, Boolean(isIntra), nBaps, nSkip);
  }

  intraFaps() {
    const r = this.reader;
    const st = this.fap;
    st.beginIntraRanges(r.read(5));
    const maskTypes = [];
    const groupMasks = [];
    for (let g = 0; g < 10; g++) {
      r.bit(); // marker
      const t = r.read(2);
      const n = GROUP_START[g + 1] - GROUP_START[g];
      maskTypes.push(t);
      const gm = [];
      if (t === 1 || t === 2) for (let k = 0; k < n; k++) gm.push(r.bit());
      groupMasks.push(gm);
    }
    st.setMask(maskTypes, groupMasks);
    r.bit(); // suggested gender
    st.codingType = r.bit();
    if (st.codingType !== 0) throw new StreamError("DCT-coded FAPs (fba_object_coding_type 1) are not supported");
    const flags = [r.bit(), r.bit(), r.bit(), r.bit()];
    const tables = [st.iMax, st.iMin, st.pMax, st.pMin];
    const signs = [1, -1, 1, -1];
    for (let t = 0; t < 4; t++) {
      if (!flags[t]) continue;
      for (let g = 1; g < 10; g++) {
        for (let j = 0, i = GROUP_START[g]; i < GROUP_START[g + 1]; i++, j++) {
          if (j % 4 === 0) r.bit(); // marker
          if (st.mask[i]) tables[t][i] = signs[t] * rangeFromV(r.read(5), st.fapQuant);
        }
      }
    }
    st.endIntraRanges();
    st.nIntra += 1;
    this.faps(true);
  }

  faps(intra) {
    const r = this.reader;
    const st = this.fap;
    const ac = this.ac;
    const q = st.fapQuant;
    if (st.mask[0]) {
      ac.reset();
      this.ve(0, 3, intra);
      ac.endSegment();
      st.visemeDef = r.bit();
    }
    if (st.mask[1]) {
      ac.reset();
      this.ve(3, 7, intra);
      ac.endSegment();
      st.initFace = r.bit();
      st.expressionDef = r.bit();
    }
    ac.reset();
    for (let i = 2; i < N_FAPS; i++) {
      if (!st.mask[i]) continue;
      const step = QP[i] * q;
      if (intra) {
        const sym = ac.decodeUniform(st.iMax[i] - st.iMin[i] + 1);
        st.prev[i] = dequant(sym + st.iMin[i], step);
      } else {
        const sym = ac.decodeAdaptive(st.models[i]);
        st.prev[i] += dequant(sym + st.pMin[i], step);
      }
    }
    ac.endSegment();
  }

  ve(lo, hi, intra) {
    const st = this.fap;
    const ac = this.ac;
    for (let k = lo; k < hi; k++) {
      const scale = VE_SCALED.has(k) ? st.fapQuant : 1;
      if (intra) {
        const sym = ac.decodeUniform(st.veIMax[k] - st.veIMin[k] + 1);
        st.vePrev[k] = dequant(sym + st.veIMin[k], scale);
      } else {
        const sym = ac.decodeAdaptive(st.veModels[k]);
        st.vePrev[k] += dequant(sym + st.vePMin[k], scale);
      }
    }
  }

  baps(intra) {
    const r = this.reader;
    const bst = this.bap;
    const ac = this.ac;
    if (intra) {
      bst.bapQuant = r.read(5);
      BAP_GROUPS.forEach((members, g) => {
        r.bit(); // marker
        const t = r.read(2);
        if (t === 1) {
          for (const b of members) bst.mask[b - 1] = Boolean(r.bit());
        } else if (t === 0 || t === 3) {
          for (const b of members) bst.mask[b - 1] = t === 3;
        } else {
          throw new StreamError(`BAP mask type 2 is not allowed (group ${g + 1})`);
        }
      });
      r.bit(); // gender
      bst.codingType = r.bit();
      if (bst.codingType !== 0) throw new StreamError("DCT-coded BAPs are not supported");
      const flags = [r.bit(), r.bit(), r.bit(), r.bit()];
      const sc = bst.bapQuant ? BAP_PRED_SCALE[bst.bapQuant] : 1;
      const tables = [bst.iMax, bst.iMin, bst.pMax, bst.pMin];
      const signs = [1, -1, 1, -1];
      for (let t = 0; t < 4; t++) {
        if (!flags[t]) continue;
        for (const members of BAP_GROUPS) {
          members.forEach((b, j) => {
            if (j % 4 === 0) r.bit(); // marker
            if (bst.mask[b - 1]) tables[t][b - 1] = signs[t] * Math.floor((r.read(5) * RANGE_DELTA) / sc);
          });
        }
      }
      for (let i = 0; i < N_BAPS; i++) {
        if (!bst.mask[i]) continue;
        if ([bst.iMax[i], bst.iMin[i], bst.pMax[i], bst.pMin[i]].some((v) => v === null)) {
          throw new StreamError(
            `BAP ${i + 1} is coded but its range table was never sent (default BAP tables are not supported)`,
          );
        }
        bst.models[i] = new AdaptiveModel(bst.pMax[i] - bst.pMin[i] + 1);
      }
      bst.seenIntra = true;
    } else if (!bst.seenIntra) {
      throw new StreamError("the first BAP frame of the stream is not intra");
    }
    ac.reset();
    let n = 0;
    for (const members of BAP_GROUPS) {
      for (const b of members) {
        const i = b - 1;
        if (!bst.mask[i]) continue;
        if (intra) ac.decodeUniform(bst.iMax[i] - bst.iMin[i] + 1);
        else ac.decodeAdaptive(bst.models[i]);
        n += 1;
      }
    }
    ac.endSegment();
    return n;
  }
}

const asBytes = (data) =>
  ArrayBuffer.isView(data)
    ? new Uint8Array(data.buffer, data.byteOffset, data.byteLength)
    : new Uint8Array(data);

/**
 * Decode a complete stream; returns `{frames, error}` (error null for a valid stream).
 * @param {Uint8Array|ArrayBuffer} data
 */
export function decodePartial(data) {
  const dec = new Decoder(asBytes(data));
  const frames = [];
  try {
    dec.startCode();
    const r = dec.reader;
    for (;;) {
      const nxt = r.peekAligned();
      if (nxt === FBA_OBJECT_END_CODE) return { frames, error: null };
      if (nxt === null && r.nBits - r.pos < 4) {
        throw new StreamError(`stream ends at bit ${r.nBits} without the end code 00 00 01 B1`);
      }
      frames.push(dec.frame());
    }
  } catch (exc) {
    if (!(exc instanceof StreamError)) throw exc;
    const err = new FbaError(`FBA stream damaged in frame ${frames.length}: ${exc.message}`, frames, dec.reader.pos);
    return { frames, error: err };
  }
}

/** Decode a complete stream (throws FbaError with `.frames` when damaged). */
export function decode(data) {
  const { frames, error } = decodePartial(data);
  if (error) throw error;
  return frames;
}

const PAD = new Uint8Array([0xff, 0xff, 0xff, 0xff]);

/**
 * Incremental decoder for a stream that arrives as binary messages (a session's or a room's).
 *
 * `push(chunk)` appends a binary message. `next({tail})` decodes one frame: with `tail` (the
 * hex or bytes of the FrameReply's `fba_tail`, the stuffing byte that closes the stream after
 * that frame) the frame is decoded as soon as its own message has arrived; without a tail a
 * frame can be decoded once a later message has brought the byte in which it ends
 * (`ready()` says so). Frames come out exactly as `decode()` of the whole stream gives them.
 */
export class FbaStreamDecoder {
  constructor() {
    this._buf = new Uint8Array(4096);
    this._len = 0;
    this._dec = null;
    this._started = false;
    this.ended = false;
  }

  /** Bytes received so far (the stream as it stands). */
  get bytes() {
    return this._buf.subarray(0, this._len);
  }

  push(chunk) {
    const b = asBytes(chunk);
    if (this._len + b.length > this._buf.length) {
      let n = this._buf.length * 2;
      while (n < this._len + b.length) n *= 2;
      const nb = new Uint8Array(n);
      nb.set(this._buf.subarray(0, this._len));
      this._buf = nb;
    }
    this._buf.set(b, this._len);
    this._len += b.length;
  }

  _view(tail) {
    const t = tail ? (typeof tail === "string" ? hexBytes(tail) : asBytes(tail)) : new Uint8Array(0);
    const v = new Uint8Array(this._len + t.length + PAD.length);
    v.set(this._buf.subarray(0, this._len));
    v.set(t, this._len);
    v.set(PAD, this._len + t.length);
    return v;
  }

  /**
   * Decode the next frame. Throws FbaError on a corrupt stream.
   * @param {{tail?: string|Uint8Array}} [opts]
   */
  next(opts = {}) {
    const view = this._view(opts.tail);
    try {
      if (!this._dec) {
        this._dec = new Decoder(view);
        this._dec.startCode();
      } else {
        this._dec.reader.setData(view);
      }
      const frame = this._dec.frame();
      const limit = (this._len + (opts.tail ? view.length - this._len - PAD.length : 0)) * 8;
      if (this._dec.reader.pos > limit) {
        throw new StreamError(`frame ${frame.index} needs bits past the data received`);
      }
      return frame;
    } catch (exc) {
      if (exc instanceof StreamError) throw new FbaError(`FBA stream damaged in frame ${this._dec ? this._dec.nFrames : 0}: ${exc.message}`);
      throw exc;
    }
  }

  /**
   * Decode every plane of the frame whose chunk came last: a chunk may hold more than one
   * plane (the stream clock codes a gap as a repeated plane with a skip count; see
   * docs/protocol.md "The stream clock"). Needs the reply's `tail`: the planes end where only
   * the stuffing of the tail byte is left. Returns the frames in order (the last is the
   * chunk's own frame).
   * @param {{tail: string|Uint8Array}} opts
   */
  nextAll(opts) {
    if (!opts || !opts.tail) throw new Error("nextAll needs the chunk's tail (fba_tail)");
    const tail = typeof opts.tail === "string" ? hexBytes(opts.tail) : asBytes(opts.tail);
    const end = (this._len + tail.length) * 8;
    const frames = [this.next({ tail })];
    for (let k = 0; k < 64 && !this._onlyStuffing(end); k++) frames.push(this.next({ tail }));
    return frames;
  }

  // Whether the bits from the decoder's position to `end` are MPEG-4 stuffing ('0' then '1's)
  _onlyStuffing(end) {
    const r = this._dec.reader;
    const rem = end - r.pos;
    if (rem <= 0) return true;
    if (rem > 8) return false;
    const save = r.pos;
    let ok = r.bit() === 0;
    for (let k = 1; ok && k < rem; k++) ok = r.bit() === 1;
    r.pos = save;
    return ok;
  }

  /** Whether the received bytes end the stream (the end code follows the last frame). */
  atEnd() {
    if (!this._dec) return false;
    this._dec.reader.setData(this._view(null));
    const v = this._dec.reader.peekAligned();
    return v === FBA_OBJECT_END_CODE;
  }
}

export function hexBytes(hex) {
  const out = new Uint8Array(hex.length / 2);
  for (let k = 0; k < out.length; k++) out[k] = parseInt(hex.substr(2 * k, 2), 16);
  return out;
}

/** The FAPs of a frame with left/right interpolation (mask type 2), as a Map FAP -> value. */
export function interpolated(frame) {
  const out = new Map(frame.faps);
  for (const [f, v] of frame.faps) {
    const other = PARTNER.get(f);
    if (other !== undefined && !out.has(other) && frame.mask_types[GROUP_OF[other - 1]] === 2) {
      out.set(other, v);
    }
  }
  return new Map([...out.entries()].sort((a, b) => a[0] - b[0]));
}

/** One line in the format of the test vectors' *.expected.txt. */
export function formatFrame(f) {
  const parts = [`${f.index} pts=${f.pts_ms} fap_quant=${f.fap_quant} frame_rate=${f.frame_rate}`];
  if (f.viseme) {
    const v = f.viseme;
    parts.push(`V(${v.select1},${v.select2},${v.blend},${v.defbit})`);
  }
  if (f.expression) {
    const e = f.expression;
    parts.push(`E(${e.select1},${e.intensity1},${e.select2},${e.intensity2},${e.init_face},${e.defbit})`);
  }
  parts.push("mt=" + f.mask_types.join(""));
  for (const [k, v] of f.faps) parts.push(`${k}=${v}`);
  return parts.join(" ");
}

export function formatFrames(frames) {
  return frames.map((f) => formatFrame(f) + "\n").join("");
}
