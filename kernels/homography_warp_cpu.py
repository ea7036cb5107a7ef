"""CPU row kernels of the homography warp in native C++ (``wp.func_native``): the hot dtypes, vectorised by clang.

Same convention and same arithmetic as ``homography_warp`` (whose module docstring states it), bit-identical to its
per-pixel kernel: each thread warps one destination row, in chunks of up to 256 columns, in two passes —

1. per column, the homography (``hinv[:, 0] · x + (hinv[:, 1] · y + hinv[:, 2])``, the divide), the four flat tap
   offsets and bilinear weights, written to small stack arrays. Interior sample points (all four taps inside) take the
   branch-free short path, which clang vectorises (AVX2/AVX-512 with Warp's ``-march=native``); the others are then
   redone with the full range handling of ``homography_warp._taps_at`` (clamping, zero weights off-image, NaN/inf);
2. per channel plane, the four-tap blend over the chunk (``w00·s00 + w01·s01 + w10·s10 + w11·s11``, in that order)
   and the store (rounded half up and clamped for uint8 outputs).

Warp's CPU backend otherwise runs a launch's threads as scalar code; this layout gives the compiler the contiguous,
branch-free loops it needs. Only float32 arithmetic with uint8/float32 sources and uint8/float32 outputs is here
(the dtypes of the training pipeline); every other combination uses ``homography_warp.warp_perspective_fwd_rows``.
Nothing here validates its inputs: ``dgbev_warp.ops.warp_perspective`` does (offsets are int32: fewer than 2^31
elements per array).
"""
import warp as wp

wp.set_module_options({"enable_backward": False})

_SNIPPET = r"""
const SRC_T* __restrict__ S = src.data;
DST_T* __restrict__ D = dst.data;
const float* __restrict__ M = hinv.data + (r / ho) * 9;
const int b = r / ho;
const int y = r - b * ho;
const float fy = (float)y;
const float a0 = M[0], a1 = M[3], a2 = M[6];
const float kx = M[1] * fy + M[2];
const float ky = M[4] * fy + M[5];
const float kw = M[7] * fy + M[8];
const int plane = h * w;
const int oplane = ho * wo;
const SRC_T* __restrict__ S0 = S + (size_t)b * (size_t)c * (size_t)plane;
DST_T* __restrict__ D0 = D + ((size_t)b * (size_t)c * (size_t)ho + (size_t)y) * (size_t)wo;
const float xmax = (float)(w - 1);
const float ymax = (float)(h - 1);
int o00[256], o01[256], o10[256], o11[256];
float w00[256], w01[256], w10[256], w11[256];
unsigned char inside[256];
for (int xs = 0; xs < wo; xs += 256) {
  const int n = wo - xs < 256 ? wo - xs : 256;
  int n_out = 0;  // sample points off the interior in this chunk
  for (int i = 0; i < n; ++i) {  // pass 1a: branch-free short path (interior sample points)
    const float fx = (float)(xs + i);
    const float sw = a2 * fx + kw;
    const float sx = (a0 * fx + kx) / sw;
    const float sy = (a1 * fx + ky) / sw;
    const bool in = sx >= 0.0f && sx < xmax && sy >= 0.0f && sy < ymax;
    const float px = in ? sx : 0.0f;
    const float py = in ? sy : 0.0f;
    const float x0f = floorf(px);
    const float y0f = floorf(py);
    const float ax = px - x0f;
    const float ay = py - y0f;
    const float wx0 = 1.0f - ax;
    const float wy0 = 1.0f - ay;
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
    const float fx = (float)(xs + i);
    const float sw = a2 * fx + kw;
    float sx = -2.0f, sy = -2.0f;
    if (sw != 0.0f) {
      sx = (a0 * fx + kx) / sw;
      sy = (a1 * fx + ky) / sw;
    }
    if (!(sx == sx && sy == sy)) {
      sx = -2.0f;
      sy = -2.0f;
    }
    sx = sx < -2.0f ? -2.0f : (sx > (float)(w + 1) ? (float)(w + 1) : sx);
    sy = sy < -2.0f ? -2.0f : (sy > (float)(h + 1) ? (float)(h + 1) : sy);
    const float x0f = floorf(sx);
    const float y0f = floorf(sy);
    const float ax = sx - x0f;
    const float ay = sy - y0f;
    int x0 = (int)x0f, y0 = (int)y0f;
    int x1 = x0 + 1, y1 = y0 + 1;
    float wx0 = 1.0f - ax, wx1 = ax, wy0 = 1.0f - ay, wy1 = ay;
    if (border == 0) {
      if (x0 < 0 || x0 >= w) wx0 = 0.0f;
      if (x1 < 0 || x1 >= w) wx1 = 0.0f;
      if (y0 < 0 || y0 >= h) wy0 = 0.0f;
      if (y1 < 0 || y1 >= h) wy1 = 0.0f;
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
    if (all_inside) {  // the common case: taps o, o + 1, o + w, o + w + 1
      for (int i = 0; i < n; ++i) {
        const SRC_T* __restrict__ T = P + o00[i];
        float v = w00[i] * (float)T[0] + w01[i] * (float)T[1] + w10[i] * (float)T[w] + w11[i] * (float)T[w + 1];
        STORE
      }
    } else {
      for (int i = 0; i < n; ++i) {
        float v = w00[i] * (float)P[o00[i]] + w01[i] * (float)P[o01[i]] + w10[i] * (float)P[o10[i]]
                  + w11[i] * (float)P[o11[i]];
        STORE
      }
    }
  }
}
"""
_STORE_FLOAT = "Q[i] = v;"
# round half up and clamp to [0, 255] (= clamp(floor(v + 0.5), 0, 255): truncation is floor once clamped to >= 0)
_STORE_U8 = "v += 0.5f; Q[i] = (unsigned char)(int)(v > 0.0f ? (v < 255.0f ? v : 255.0f) : 0.0f);"


def _snippet(src_t: str, dst_t: str) -> str:
    store = _STORE_U8 if dst_t == "unsigned char" else _STORE_FLOAT
    return _SNIPPET.replace("SRC_T", src_t).replace("DST_T", dst_t).replace("STORE", store)


_WP_TYPES = {"uint8": (wp.uint8, "unsigned char"), "float32": (wp.float32, "float")}


def _row_kernel(src_name: str, dst_name: str):
    """The row kernel of one (source, destination) dtype pair: func_native takes concrete types, so one each."""
    (src_t, src_c), (dst_t, dst_c) = _WP_TYPES[src_name], _WP_TYPES[dst_name]

    @wp.func_native(_snippet(src_c, dst_c))
    def row(src: wp.array(dtype=src_t), hinv: wp.array(dtype=wp.float32), c: int, h: int, w: int, ho: int, wo: int,
            border: int, r: int, dst: wp.array(dtype=dst_t)):
        ...

    def rows(src: wp.array(dtype=src_t), hinv: wp.array(dtype=wp.float32), c: int, h: int, w: int, ho: int, wo: int,
             border: int, row_start: int, dst: wp.array(dtype=dst_t)):
        # src [B*C*H*W], hinv [B*9] destination -> source, dst [B*C*ho*wo]: flat views; one thread per destination row
        row(src, hinv, c, h, w, ho, wo, border, row_start + wp.tid(), dst)

    rows.__name__ = rows.__qualname__ = f"rows_{src_name}_{dst_name}"
    return wp.kernel(rows)


# (source dtype name, destination dtype name) -> kernel; the caller picks by torch dtype names
ROW_KERNELS = {(s, d): _row_kernel(s, d) for s in _WP_TYPES for d in _WP_TYPES}
