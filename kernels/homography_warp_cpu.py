"""The CPU forward kernel of the homography warp: one thread per destination row, native C++ (``wp.func_native``).

Same convention and same arithmetic as ``homography_warp`` (whose module docstring states it), bit-identical to its
per-pixel kernel (the CUDA path). Warp's CPU backend runs a launch's threads one after another as scalar code; this
layout gives the compiler contiguous, branch-free loops instead. Each thread warps one destination row, in chunks of
up to 256 columns, in two passes —

1. per column, the homography (``hinv[:, 0] · x + (hinv[:, 1] · y + hinv[:, 2])``, the divide), the four flat tap
   offsets and bilinear weights, written to small stack arrays. Interior sample points (all four taps inside) take the
   branch-free short path, which clang vectorises (AVX2/AVX-512 with Warp's ``-march=native``); the others are then
   redone with the full range handling of ``homography_warp._taps_at`` (clamping, zero weights off-image, NaN/inf).
   The chunk's source lines of every channel are then prefetched (rotated rows jump between source rows, which
   defeats the hardware prefetcher);
2. per channel plane, the four-tap blend over the chunk (``w00·s00 + w01·s01 + w10·s10 + w11·s11``, in that order)
   and the store (rounded half up and clamped for uint8 outputs). For uint8 sources the four taps of a column are
   first packed into one uint32 (two 16-bit loads on the interior path) and the blend runs as a vector loop over
   them, since the scalar int → float conversions bound the direct loop (docs/benchmarks.md).

One kernel per (source, destination) dtype pair of uint8/float16/float32/float64; the arithmetic is float64 when
either is float64, else float32 (``dgbev_warp.reference.warp_perspective.compute_dtype``), and ``hinv`` has that
dtype. The flattened ``B × H_out`` rows are dealt in blocks of ``ROW_BLOCK`` rows round-robin over ``parts``
launches, launch ``part`` taking blocks ``part, part + parts, …``, so the caller can run the parts concurrently (one
launch per core) with balanced work: the cost of a row depends on where its samples fall (chunks with off-image
samples take the slow path), and contiguous halves of a rig's batch differed by 1.35× in time. Nothing here
validates its inputs: ``dgbev_warp.ops.warp_perspective`` does (offsets are int32: fewer than 2^31 elements per array).
"""
import warp as wp

# one thread per launched item, no grid-stride loop (Warp's lean launch: fewer registers and instructions a thread)
wp.set_module_options({"enable_backward": False, "default_grid_stride": False})

ROW_BLOCK = wp.constant(8)  # rows per block dealt to the concurrent launches


def launch_dim(n_rows: int, part: int, parts: int) -> int:
    """Threads of launch ``part`` of ``parts`` over ``n_rows`` rows (its blocks × ``ROW_BLOCK``; 0: nothing to do)."""
    n_blocks = -(-n_rows // ROW_BLOCK)
    return max(0, -(-(n_blocks - part) // parts)) * ROW_BLOCK


_SNIPPET = r"""
const SRC_T* __restrict__ S = src.data;
DST_T* __restrict__ D = dst.data;
const int b = r / ho;
const CT* __restrict__ M = hinv.data + b * 9;
const int y = r - b * ho;
const CT fy = (CT)y;
const CT a0 = M[0], a1 = M[3], a2 = M[6];
const CT kx = M[1] * fy + M[2];
const CT ky = M[4] * fy + M[5];
const CT kw = M[7] * fy + M[8];
const int plane = h * w;
const int oplane = ho * wo;
const SRC_T* __restrict__ S0 = S + (size_t)b * (size_t)c * (size_t)plane;
DST_T* __restrict__ D0 = D + ((size_t)b * (size_t)c * (size_t)ho + (size_t)y) * (size_t)wo;
const CT xmax = (CT)(w - 1);
const CT ymax = (CT)(h - 1);
int o00[256], o01[256], o10[256], o11[256];
CT w00[256], w01[256], w10[256], w11[256];
unsigned char inside[256];
for (int xs = 0; xs < wo; xs += 256) {
  const int n = wo - xs < 256 ? wo - xs : 256;
  int n_out = 0;  // sample points off the interior in this chunk
  for (int i = 0; i < n; ++i) {  // pass 1a: branch-free short path (interior sample points)
    const CT fx = (CT)(xs + i);
    const CT sw = a2 * fx + kw;
    const CT sx = (a0 * fx + kx) / sw;
    const CT sy = (a1 * fx + ky) / sw;
    const bool in = sx >= ((CT)0.0) && sx < xmax && sy >= ((CT)0.0) && sy < ymax;
    const CT px = in ? sx : ((CT)0.0);
    const CT py = in ? sy : ((CT)0.0);
    const CT x0f = wp::floor(px);
    const CT y0f = wp::floor(py);
    const CT ax = px - x0f;
    const CT ay = py - y0f;
    const CT wx0 = ((CT)1.0) - ax;
    const CT wy0 = ((CT)1.0) - ay;
    w00[i] = wy0 * wx0;
    w01[i] = wy0 * ax;
    w10[i] = ay * wx0;
    w11[i] = ay * ax;
    const int o = (int)y0f * w + (int)x0f;
    o00[i] = o;
    o01[i] = o + 1;
    o10[i] = o + w;
    o11[i] = o + w + 1;
    inside[i] = in;
    n_out += !in;
  }
  const bool all_inside = n_out == 0;
  for (int i = 0; i < n; i += 4) {  // prefetch the chunk's source lines of every channel (rows jump: no HW prefetch)
    for (int ch = 0; ch < c; ++ch) {
      const SRC_T* P = S0 + (size_t)ch * (size_t)plane;
      __builtin_prefetch(P + o00[i]);
      __builtin_prefetch(P + o10[i]);
    }
  }
  for (int i = 0; n_out > 0 && i < n; ++i) {  // pass 1b: the others, with homography_warp._taps_at's range handling
    if (inside[i]) continue;
    --n_out;
    const CT fx = (CT)(xs + i);
    const CT sw = a2 * fx + kw;
    CT sx = ((CT)-2.0), sy = ((CT)-2.0);
    if (sw != ((CT)0.0)) {
      sx = (a0 * fx + kx) / sw;
      sy = (a1 * fx + ky) / sw;
    }
    if (!(sx == sx && sy == sy)) {
      sx = ((CT)-2.0);
      sy = ((CT)-2.0);
    }
    sx = sx < ((CT)-2.0) ? ((CT)-2.0) : (sx > (CT)(w + 1) ? (CT)(w + 1) : sx);
    sy = sy < ((CT)-2.0) ? ((CT)-2.0) : (sy > (CT)(h + 1) ? (CT)(h + 1) : sy);
    const CT x0f = wp::floor(sx);
    const CT y0f = wp::floor(sy);
    const CT ax = sx - x0f;
    const CT ay = sy - y0f;
    int x0 = (int)x0f, y0 = (int)y0f;
    int x1 = x0 + 1, y1 = y0 + 1;
    CT wx0 = ((CT)1.0) - ax, wx1 = ax, wy0 = ((CT)1.0) - ay, wy1 = ay;
    if (border == 0) {
      if (x0 < 0 || x0 >= w) wx0 = ((CT)0.0);
      if (x1 < 0 || x1 >= w) wx1 = ((CT)0.0);
      if (y0 < 0 || y0 >= h) wy0 = ((CT)0.0);
      if (y1 < 0 || y1 >= h) wy1 = ((CT)0.0);
    }
    x0 = x0 < 0 ? 0 : (x0 > w - 1 ? w - 1 : x0);
    x1 = x1 < 0 ? 0 : (x1 > w - 1 ? w - 1 : x1);
    y0 = y0 < 0 ? 0 : (y0 > h - 1 ? h - 1 : y0);
    y1 = y1 < 0 ? 0 : (y1 > h - 1 ? h - 1 : y1);
    w00[i] = wy0 * wx0;
    w01[i] = wy0 * wx1;
    w10[i] = wy1 * wx0;
    w11[i] = wy1 * wx1;
    o00[i] = y0 * w + x0;
    o01[i] = y0 * w + x1;
    o10[i] = y1 * w + x0;
    o11[i] = y1 * w + x1;
  }
  for (int ch = 0; ch < c; ++ch) {  // pass 2: blend and store, one channel plane at a time
    const SRC_T* __restrict__ P = S0 + (size_t)ch * (size_t)plane;
    DST_T* __restrict__ Q = D0 + (size_t)ch * (size_t)oplane + xs;
    BLEND
  }
}
"""
# pass 2 for float sources: the four-tap blend straight from the source plane
_BLEND_FLOAT = r"""
    if (all_inside) {  // the common case: taps o, o + 1, o + w, o + w + 1
      for (int i = 0; i < n; ++i) {
        const SRC_T* __restrict__ T = P + o00[i];
        CT v = w00[i] * (CT)T[0] + w01[i] * (CT)T[1] + w10[i] * (CT)T[w] + w11[i] * (CT)T[w + 1];
        STORE
      }
    } else {
      for (int i = 0; i < n; ++i) {
        CT v = w00[i] * (CT)P[o00[i]] + w01[i] * (CT)P[o01[i]] + w10[i] * (CT)P[o10[i]]
                  + w11[i] * (CT)P[o11[i]];
        STORE
      }
    }"""
# pass 2 for uint8 sources: the scalar int -> float conversions (one per tap) bound the loop above, so the four taps
# of each column are first packed into one uint32 (two 16-bit loads where all taps are interior), then unpacked,
# converted and blended in a loop clang vectorises; same expression, same order, so the same bits
_BLEND_U8 = r"""
    unsigned int tap[256];  // byte k of tap[i]: tap k (00, 01, 10, 11) of column i
    if (all_inside) {
      for (int i = 0; i < n; ++i) {
        const unsigned char* __restrict__ T = P + o00[i];
        unsigned short lo, hi;
        __builtin_memcpy(&lo, T, 2);  // little-endian (x86-64, aarch64): T[0] | T[1] << 8
        __builtin_memcpy(&hi, T + w, 2);
        tap[i] = (unsigned int)lo | ((unsigned int)hi << 16);
      }
    } else {
      for (int i = 0; i < n; ++i)
        tap[i] = (unsigned int)P[o00[i]] | ((unsigned int)P[o01[i]] << 8) | ((unsigned int)P[o10[i]] << 16)
                 | ((unsigned int)P[o11[i]] << 24);
    }
    for (int i = 0; i < n; ++i) {
      const unsigned int t = tap[i];
      CT v = w00[i] * (CT)(int)(t & 255u) + w01[i] * (CT)(int)((t >> 8) & 255u)
             + w10[i] * (CT)(int)((t >> 16) & 255u) + w11[i] * (CT)(int)(t >> 24);
      STORE
    }"""
_STORE_FLOAT = "Q[i] = (DST_T)v;"
# round half up and clamp to [0, 255] (= clamp(floor(v + 0.5), 0, 255): truncation is floor once clamped to >= 0)
_STORE_U8 = "v += ((CT)0.5); Q[i] = (unsigned char)(int)(v > ((CT)0) ? (v < ((CT)255) ? v : ((CT)255)) : ((CT)0));"

# dtype name -> (Warp type, C++ type)
_TYPES = {
    "uint8": (wp.uint8, "unsigned char"),
    "float16": (wp.float16, "wp::half"),
    "float32": (wp.float32, "float"),
    "float64": (wp.float64, "double"),
}


def _row_kernel(src_name: str, dst_name: str):
    """The row kernel of one (source, destination) dtype pair: func_native takes concrete types, so one each."""
    (src_t, src_c), (dst_t, dst_c) = _TYPES[src_name], _TYPES[dst_name]
    ct, ct_c = (wp.float64, "double") if "float64" in (src_name, dst_name) else (wp.float32, "float")
    store = _STORE_U8 if dst_name == "uint8" else _STORE_FLOAT
    blend = _BLEND_U8 if src_name == "uint8" else _BLEND_FLOAT
    code = _SNIPPET.replace("BLEND", blend).replace("STORE", store)
    code = code.replace("SRC_T", src_c).replace("DST_T", dst_c).replace("CT", ct_c)

    @wp.func_native(code)
    def row(src: wp.array(dtype=src_t), hinv: wp.array(dtype=ct), c: int, h: int, w: int, ho: int, wo: int,
            border: int, r: int, dst: wp.array(dtype=dst_t)):
        ...

    def rows(src: wp.array(dtype=src_t), hinv: wp.array(dtype=ct), c: int, h: int, w: int, ho: int, wo: int,
             border: int, part: int, parts: int, n_rows: int, dst: wp.array(dtype=dst_t)):
        # src [B*C*H*W], hinv [B*9] destination -> source, dst [B*C*ho*wo]: flat views; one thread per destination row
        t = wp.tid()
        r = ((t // ROW_BLOCK) * parts + part) * ROW_BLOCK + t % ROW_BLOCK
        if r < n_rows:
            row(src, hinv, c, h, w, ho, wo, border, r, dst)

    rows.__name__ = rows.__qualname__ = f"rows_{src_name}_{dst_name}"
    return wp.kernel(rows)


# (source dtype name, destination dtype name) -> kernel, for every pair
ROW_KERNELS = {(s, d): _row_kernel(s, d) for s in _TYPES for d in _TYPES}
