/* The occlusion test's loops that numpy has no single vectorised call for (visibility.py,
 * occlusion_buffer.py, envelope.py), as a CPython extension the install compiles:
 *   project      the sightline coordinates of float64 points as float32 columns, with extremes;
 *   scale_splat  cell coordinates and depth codes in place, then each point's exact cone value at
 *                the 4 cell centres around it min-scattered into the uint16 grid, keeping each
 *                cell's nearest point (apex record); np.minimum.at cost ~5 ns an element here,
 *                4 calls a point;
 *   splat        the same splat into a float32 buffer (the labelled path's per-label grids);
 *   chamfer      envelope._chamfer's Jacobi passes;
 *   bilinear_less  the bilinear read and compare, with the exact apex-record test;
 *   exact_hits   visibility._exact_from_coords's pair test.
 * The same arithmetic in the same order as the numpy versions (built with -ffp-contract=off: no
 * FMA; -fno-math-errno lets sqrtf inline), so splat, grid and chamfer are bit for bit theirs and
 * exact_hits gives the reference's answer. All release the GIL (the daemon's other stage threads
 * keep running); arguments go through the buffer protocol (numpy arrays, no numpy headers at
 * build time) and are checked, indices bounds-checked. SSE2 (x86-64's baseline) four points at
 * a time where it helps; plain C elsewhere. */
#define PY_SSIZE_T_CLEAN
#include <Python.h>
#include <math.h>
#include <stdint.h>
#include <string.h>
#ifdef __SSE2__
#include <emmintrin.h>
#endif

/* One argument's buffer, checked (format, item size, C order, writable); on failure the view
 * holds nothing (obj NULL), so callers zero their views and release them all at the end
 * (PyBuffer_Release does nothing for an empty view). */
static int get_buf(PyObject *obj, Py_buffer *view, const char *name, const char *fmt, Py_ssize_t item,
                   int writable) {
    int flags = PyBUF_C_CONTIGUOUS | PyBUF_FORMAT | (writable ? PyBUF_WRITABLE : 0);
    if (PyObject_GetBuffer(obj, view, flags) != 0) {
        view->obj = NULL;
        PyErr_Format(PyExc_ValueError, "%s: expected a C-contiguous%s array", name, writable ? " writable" : "");
        return -1;
    }
    const char *f = view->format ? view->format : "B";
    if (*f == '<' || *f == '=' || *f == '@') f++;
    if (view->itemsize != item || strcmp(f, fmt) != 0) {
        PyErr_Format(PyExc_ValueError, "%s: expected items of format '%s' (%zd bytes), got '%s' (%zd bytes)",
                     name, fmt, item, f, view->itemsize);
        PyBuffer_Release(view);
        return -1;
    }
    return 0;
}

/* Whether a point's cell and the cells right of and below it lie in the rows x cols grid, the
 * bound every kernel checks before it touches a cell (NaN fails too; non-negative coordinates
 * then truncate to their floor without a libm call). */
static inline int inside(float y, float x, Py_ssize_t rows, Py_ssize_t cols) {
    return y >= 0.0f && x >= 0.0f && y < (float)(rows - 1) && x < (float)(cols - 1);
}

#ifdef __SSE2__
static inline int inside_four(__m128 vy, __m128 vx, Py_ssize_t rows, Py_ssize_t cols) {
    __m128 zero = _mm_setzero_ps();
    __m128 ok = _mm_and_ps(_mm_and_ps(_mm_cmpge_ps(vy, zero), _mm_cmpge_ps(vx, zero)),
                           _mm_and_ps(_mm_cmplt_ps(vy, _mm_set1_ps((float)(rows - 1))),
                                      _mm_cmplt_ps(vx, _mm_set1_ps((float)(cols - 1)))));
    return _mm_movemask_ps(ok) == 0xF;
}
#endif

/* Each cell's nearest point (its "apex" record, which bilinear_less tests exactly), packed in a
 * uint32 so that keeping the nearest is one unsigned minimum: the depth code rounded up (high
 * 16 bits), then the point's offset in the cell in 1/256 cell per axis (rounded down). Ties of
 * the code keep either point: each record is conservative (see apex_hides). 4 bytes a cell
 * keep the records in L2 beside the grids (a float triple was 1.5 MB at 200k points). */
static inline uint32_t pack_apex(float a, float dy, float dx) {
    int32_t c = (int32_t)a;
    c += (float)c < a;  /* ceil for a >= 0 */
    c = c > 65535 ? 65535 : c;
    return ((uint32_t)c << 16) | ((uint32_t)(int32_t)(dy * 256.0f) << 8) | (uint32_t)(int32_t)(dx * 256.0f);
}

static inline void keep_apex(uint32_t *rec, Py_ssize_t k, float dy, float dx, float a) {
    uint32_t v = pack_apex(a, dy, dx);
    rec[k] = v < rec[k] ? v : rec[k];
}

/* Into a float32 buffer (``buf``) or, when ``codes`` is not NULL, straight into the uint16 grid:
 * min(trunc(v), far) per corner, which is what truncating the float buffer's minimum gives
 * (envelope.finish_envelope), so the grid is the same while half the bytes stay in cache. */
static inline void put(float *buf, uint16_t *codes, Py_ssize_t k, float v, float far) {
    if (codes) {
        v = v < far ? v : far;
        uint16_t c = (uint16_t)(int32_t)v;
        codes[k] = c < codes[k] ? c : codes[k];
    } else {
        buf[k] = v < buf[k] ? v : buf[k];  /* branch-free (minss): a branch mispredicts every other corner */
    }
}

/* One point's splat; returns 0 when it falls outside the grid (rows x cols). */
static inline int splat_one(float *buf, uint16_t *codes, float far, uint32_t *rec, Py_ssize_t rows, Py_ssize_t cols,
                            float y, float x, float a, float s) {
    if (!inside(y, x, rows, cols)) return 0;
    float fy = (float)(Py_ssize_t)y, fx = (float)(Py_ssize_t)x;
    float t = fy * (float)cols;
    t += fx;  /* envelope._splat's float32 index, exact below 2^24 cells */
    Py_ssize_t k = (Py_ssize_t)t;
    float dy = y - fy, dx = x - fx;
    if (rec) keep_apex(rec, k, dy, dx, a);
    float y0 = dy * s, y1 = s - y0, x0 = dx * s, x1 = s - x0;
    y0 *= y0; y1 *= y1; x0 *= x0; x1 *= x1;
    put(buf, codes, k, sqrtf(y0 + x0) + a, far);
    put(buf, codes, k + 1, sqrtf(y0 + x1) + a, far);
    put(buf, codes, k + cols, sqrtf(y1 + x0) + a, far);
    put(buf, codes, k + cols + 1, sqrtf(y1 + x1) + a, far);
    return 1;
}

#ifdef __SSE2__
/* Four points at once: the same lane-wise float32 operations as splat_one (so the same bits),
 * with the 16 square roots in 4 sqrtps; the scatter itself stays scalar. Returns 0 when a
 * point of the group is outside the grid (the caller redoes the group point by point). */
static inline int splat_four(float *buf, uint16_t *codes, float far, uint32_t *rec, Py_ssize_t rows,
                             Py_ssize_t cols, const float *y, const float *x, const float *a, float s) {
    __m128 vy = _mm_loadu_ps(y), vx = _mm_loadu_ps(x);
    if (!inside_four(vy, vx, rows, cols)) return 0;
    __m128 fy = _mm_cvtepi32_ps(_mm_cvttps_epi32(vy)), fx = _mm_cvtepi32_ps(_mm_cvttps_epi32(vx));
    __m128i k = _mm_cvttps_epi32(_mm_add_ps(_mm_mul_ps(fy, _mm_set1_ps((float)cols)), fx));
    __m128 vs = _mm_set1_ps(s), va = _mm_loadu_ps(a);
    __m128 ry = _mm_sub_ps(vy, fy), rx = _mm_sub_ps(vx, fx);
    __m128 y0 = _mm_mul_ps(ry, vs), x0 = _mm_mul_ps(rx, vs);
    __m128 y1 = _mm_sub_ps(vs, y0), x1 = _mm_sub_ps(vs, x0);
    y0 = _mm_mul_ps(y0, y0); y1 = _mm_mul_ps(y1, y1); x0 = _mm_mul_ps(x0, x0); x1 = _mm_mul_ps(x1, x1);
    int idx[4];
    _mm_storeu_si128((__m128i *)idx, k);
    __m128 v[4] = {_mm_add_ps(_mm_sqrt_ps(_mm_add_ps(y0, x0)), va), _mm_add_ps(_mm_sqrt_ps(_mm_add_ps(y0, x1)), va),
                   _mm_add_ps(_mm_sqrt_ps(_mm_add_ps(y1, x0)), va), _mm_add_ps(_mm_sqrt_ps(_mm_add_ps(y1, x1)), va)};
    Py_ssize_t off[4] = {0, 1, cols, cols + 1};
    if (rec) {  /* pack_apex lane-wise: the code rounded up, the offsets in 1/256 cell */
        __m128 vc = _mm_min_ps(va, _mm_set1_ps(65535.0f));
        __m128i c = _mm_cvttps_epi32(vc);
        c = _mm_sub_epi32(c, _mm_castps_si128(_mm_cmplt_ps(_mm_cvtepi32_ps(c), vc)));  /* +1 where below */
        __m128i py = _mm_cvttps_epi32(_mm_mul_ps(ry, _mm_set1_ps(256.0f)));
        __m128i px = _mm_cvttps_epi32(_mm_mul_ps(rx, _mm_set1_ps(256.0f)));
        uint32_t pk[4];
        _mm_storeu_si128((__m128i *)pk, _mm_or_si128(_mm_or_si128(_mm_slli_epi32(c, 16), _mm_slli_epi32(py, 8)), px));
        for (int j = 0; j < 4; j++) rec[idx[j]] = pk[j] < rec[idx[j]] ? pk[j] : rec[idx[j]];
    }
    if (codes) {  /* min(trunc(v), far) lane-wise, then the scalar minimum into the grid */
        __m128 vf = _mm_set1_ps(far);
        for (int c = 0; c < 4; c++) {
            int iv[4];
            _mm_storeu_si128((__m128i *)iv, _mm_cvttps_epi32(_mm_min_ps(v[c], vf)));
            for (int j = 0; j < 4; j++) {
                uint16_t *g = codes + idx[j] + off[c], cv = (uint16_t)iv[j];
                *g = cv < *g ? cv : *g;
            }
        }
    } else {
        for (int c = 0; c < 4; c++) {
            float fv[4];
            _mm_storeu_ps(fv, v[c]);
            for (int j = 0; j < 4; j++) put(buf, NULL, idx[j] + off[c], fv[j], far);
        }
    }
    return 1;
}
#endif

static PyObject *splat(PyObject *self, PyObject *args) {
    PyObject *ob, *oy, *ox, *oa;
    Py_ssize_t cols;
    float s;
    if (!PyArg_ParseTuple(args, "OnOOOf", &ob, &cols, &oy, &ox, &oa, &s)) return NULL;
    Py_buffer vb = {0}, vy = {0}, vx = {0}, va = {0};
    Py_ssize_t n, size, bad = -1;
    if (get_buf(ob, &vb, "buf", "f", 4, 1) || get_buf(oy, &vy, "y", "f", 4, 0) || get_buf(ox, &vx, "x", "f", 4, 0)
        || get_buf(oa, &va, "a", "f", 4, 0)) goto done;
    n = va.len / 4, size = vb.len / 4;
    if (vy.len != va.len || vx.len != va.len || cols < 2 || size % cols || size / cols < 2 || size >= (1 << 24)) {
        PyErr_SetString(PyExc_ValueError, "splat: y, x and a must have one length; buf rows x cols >= 2x2, < 2^24");
    } else {
        float *buf = (float *)vb.buf;
        const float *y = (const float *)vy.buf, *x = (const float *)vx.buf, *a = (const float *)va.buf;
        Py_ssize_t rows = size / cols, i = 0;
        Py_BEGIN_ALLOW_THREADS
#ifdef __SSE2__
        for (; i + 4 <= n; i += 4)
            if (!splat_four(buf, NULL, 0.0f, NULL, rows, cols, y + i, x + i, a + i, s)) break;
#endif
        for (; i < n; i++)
            if (!splat_one(buf, NULL, 0.0f, NULL, rows, cols, y[i], x[i], a[i], s)) { bad = i; break; }
        Py_END_ALLOW_THREADS
        if (bad >= 0)
            PyErr_Format(PyExc_IndexError, "splat: point %zd at (y %g, x %g) falls outside the %zd x %zd grid",
                         bad, (double)y[bad], (double)x[bad], rows, cols);
    }
done:
    PyBuffer_Release(&vb); PyBuffer_Release(&vy); PyBuffer_Release(&vx); PyBuffer_Release(&va);
    if (PyErr_Occurred()) return NULL;
    Py_RETURN_NONE;
}

/* Whether the apex record of the point's cell hides it exactly: the record's cone, a_r +
 * |w - w_r| step, below a - thr_exact. The bilinear read of a cone overestimates it by up to
 * 0.71 cell x step near its apex, so a point straight behind a near neighbour (on a voxel
 * lattice, lines of points along the sightline) is otherwise missed. Conservative: the code is
 * rounded up and the offset's rounding (<= sqrt(2)/512 cell) is added to the distance, so a
 * point it hides is hidden by the definition. Only the own cell: the 8 around it add ~0.1-0.2 %
 * agreement for 9 scattered reads a point. (iy, ix): the point's cell. */
#define APEX_POS_ERR 0.0027621f /* sqrt(2) / 512 cells */
static inline int apex_hides(const uint32_t *rec, Py_ssize_t k, float dy, float dx, float a, float step,
                             float thr_exact) {
    uint32_t r = rec[k];
    float da = a - thr_exact - (float)(r >> 16) - APEX_POS_ERR * step;
    if (da <= 0.0f) return 0;
    float ey = dy - ((float)((r >> 8) & 255u) + 0.5f) * (1.0f / 256.0f);
    float ex = dx - ((float)(r & 255u) + 0.5f) * (1.0f / 256.0f);
    return (ey * ey + ex * ex) * (step * step) < da * da;
}

/* One point: bilinear(F at x, y) < a - thr (1/0), or -1 when outside the grid. */
static inline int bilinear_one(const uint16_t *F, Py_ssize_t rows, Py_ssize_t cols, float x, float y, float a,
                               float thr) {
    if (!inside(y, x, rows, cols)) return -1;
    Py_ssize_t iy = (Py_ssize_t)y, ix = (Py_ssize_t)x;  /* floor: non-negative */
    const uint16_t *f = F + iy * cols + ix;
    float wy = y - (float)iy, wx = x - (float)ix;
    float top = (1.0f - wx) * (float)f[0] + wx * (float)f[1];
    float bot = (1.0f - wx) * (float)f[cols] + wx * (float)f[cols + 1];
    return ((1.0f - wy) * top + wy * bot) < a - thr;
}

#ifdef __SSE2__
/* Four points, the same lane-wise operations as bilinear_one and apex_hides (rec: NULL for
 * none); 0 when one is outside the grid. */
static inline int bilinear_four(const uint16_t *F, const uint32_t *rec, Py_ssize_t rows, Py_ssize_t cols,
                                const float *x, const float *y, const float *a, float thr, float step,
                                float thr_exact, unsigned char *out) {
    __m128 vy = _mm_loadu_ps(y), vx = _mm_loadu_ps(x), zero = _mm_setzero_ps();
    if (!inside_four(vy, vx, rows, cols)) return 0;
    __m128i iy = _mm_cvttps_epi32(vy), ix = _mm_cvttps_epi32(vx);
    int ry[4], rx[4];
    _mm_storeu_si128((__m128i *)ry, iy);
    _mm_storeu_si128((__m128i *)rx, ix);
    int g[4][4];
    uint32_t r[4];
    for (int j = 0; j < 4; j++) {
        Py_ssize_t k = (Py_ssize_t)ry[j] * cols + rx[j];
        const uint16_t *f = F + k;
        g[0][j] = f[0]; g[1][j] = f[1]; g[2][j] = f[cols]; g[3][j] = f[cols + 1];
        if (rec) r[j] = rec[k];
    }
    __m128 one = _mm_set1_ps(1.0f);
    __m128 wy = _mm_sub_ps(vy, _mm_cvtepi32_ps(iy)), wx = _mm_sub_ps(vx, _mm_cvtepi32_ps(ix));
    __m128 ux = _mm_sub_ps(one, wx);
    __m128 top = _mm_add_ps(_mm_mul_ps(ux, _mm_cvtepi32_ps(_mm_loadu_si128((__m128i *)g[0]))),
                            _mm_mul_ps(wx, _mm_cvtepi32_ps(_mm_loadu_si128((__m128i *)g[1]))));
    __m128 bot = _mm_add_ps(_mm_mul_ps(ux, _mm_cvtepi32_ps(_mm_loadu_si128((__m128i *)g[2]))),
                            _mm_mul_ps(wx, _mm_cvtepi32_ps(_mm_loadu_si128((__m128i *)g[3]))));
    __m128 v = _mm_add_ps(_mm_mul_ps(_mm_sub_ps(one, wy), top), _mm_mul_ps(wy, bot));
    __m128 va = _mm_loadu_ps(a);
    __m128 hid = _mm_cmplt_ps(v, _mm_sub_ps(va, _mm_set1_ps(thr)));
    if (rec) {  /* apex_hides for the 4 lanes, without branches (they mispredict half the time) */
        __m128i vr = _mm_loadu_si128((const __m128i *)r), b8 = _mm_set1_epi32(255);
        __m128 half = _mm_set1_ps(0.5f), inv = _mm_set1_ps(1.0f / 256.0f), vstep = _mm_set1_ps(step);
        __m128 da = _mm_sub_ps(_mm_sub_ps(_mm_sub_ps(va, _mm_set1_ps(thr_exact)), _mm_cvtepi32_ps(_mm_srli_epi32(vr, 16))),
                               _mm_set1_ps(APEX_POS_ERR * step));
        __m128 ey = _mm_sub_ps(wy, _mm_mul_ps(_mm_add_ps(_mm_cvtepi32_ps(_mm_and_si128(_mm_srli_epi32(vr, 8), b8)), half), inv));
        __m128 ex = _mm_sub_ps(wx, _mm_mul_ps(_mm_add_ps(_mm_cvtepi32_ps(_mm_and_si128(vr, b8)), half), inv));
        __m128 d2 = _mm_mul_ps(_mm_add_ps(_mm_mul_ps(ey, ey), _mm_mul_ps(ex, ex)), _mm_mul_ps(vstep, vstep));
        hid = _mm_or_ps(hid, _mm_and_ps(_mm_cmpgt_ps(da, zero), _mm_cmplt_ps(d2, _mm_mul_ps(da, da))));
    }
    int m = _mm_movemask_ps(hid);
    for (int j = 0; j < 4; j++) out[j] = (m >> j) & 1;
    return 1;
}
#endif

static PyObject *bilinear_less(PyObject *self, PyObject *args) {
    PyObject *oF, *ox, *oy, *oa, *oo, *orec = Py_None;
    Py_ssize_t rows, cols;
    float thr, step = 0.0f, thr_exact = 0.0f;
    if (!PyArg_ParseTuple(args, "OnnOOOfO|Off", &oF, &rows, &cols, &ox, &oy, &oa, &thr, &oo, &orec, &step,
                          &thr_exact)) return NULL;
    Py_buffer vF = {0}, vx = {0}, vy = {0}, va = {0}, vo = {0}, vr = {0};
    int has_rec = orec != Py_None;
    Py_ssize_t n, bad = -1;
    if ((has_rec && get_buf(orec, &vr, "rec", "I", 4, 0)) || get_buf(oF, &vF, "F", "H", 2, 0)
        || get_buf(ox, &vx, "x", "f", 4, 0) || get_buf(oy, &vy, "y", "f", 4, 0) || get_buf(oa, &va, "a", "f", 4, 0)
        || get_buf(oo, &vo, "out", "?", 1, 1)) goto done;
    if (has_rec && (vr.len != 4 * rows * cols || !(thr_exact > 0.0f))) {
        PyErr_SetString(PyExc_ValueError, "bilinear_less: rec must hold a uint32 per cell of F; thr_exact > 0");
        goto done;
    }
    n = va.len / 4;
    if (vx.len != va.len || vy.len != va.len || vo.len != n || rows < 2 || cols < 2 || vF.len != rows * cols * 2
        || rows * cols >= (1 << 24)) {
        PyErr_SetString(PyExc_ValueError,
                        "bilinear_less: x, y, a, out must have one length; F rows x cols >= 2x2, < 2^24");
    } else {
        const uint16_t *F = (const uint16_t *)vF.buf;
        const float *x = (const float *)vx.buf, *y = (const float *)vy.buf, *a = (const float *)va.buf;
        unsigned char *out = (unsigned char *)vo.buf;
        const uint32_t *rec = has_rec ? (const uint32_t *)vr.buf : NULL;
        Py_ssize_t i = 0;
        Py_BEGIN_ALLOW_THREADS
#ifdef __SSE2__
        for (; i + 4 <= n; i += 4) {
            if (!bilinear_four(F, rec, rows, cols, x + i, y + i, a + i, thr, step, thr_exact, out + i)) break;
        }
#endif
        for (; i < n; i++) {
            int r = bilinear_one(F, rows, cols, x[i], y[i], a[i], thr);
            if (r < 0) { bad = i; break; }
            if (!r && rec) {
                Py_ssize_t iy = (Py_ssize_t)y[i], ix = (Py_ssize_t)x[i];
                r = apex_hides(rec, iy * cols + ix, y[i] - (float)iy, x[i] - (float)ix, a[i], step, thr_exact);
            }
            out[i] = (unsigned char)r;
        }
        Py_END_ALLOW_THREADS
        if (bad >= 0)
            PyErr_Format(PyExc_IndexError, "bilinear_less: point %zd at (y %g, x %g) is outside the %zd x %zd grid",
                         bad, (double)y[bad], (double)x[bad], rows, cols);
    }
done:
    PyBuffer_Release(&vF); PyBuffer_Release(&vx); PyBuffer_Release(&vy); PyBuffer_Release(&va);
    PyBuffer_Release(&vo); PyBuffer_Release(&vr);
    if (PyErr_Occurred()) return NULL;
    Py_RETURN_NONE;
}

/* project(pts, m0..m11, a, y, x) -> (a_lo, a_hi, y_lo, y_hi, x_lo, x_hi): rows of the 3x4 matrix
 * applied to float64 points (N, 3), written as float32 columns (computed in double); the
 * extremes are NaN when any coordinate is not finite (the caller reports it). */
static PyObject *project(PyObject *self, PyObject *args) {
    PyObject *op, *oa, *oy, *ox;
    double m[12];
    if (!PyArg_ParseTuple(args, "OddddddddddddOOO", &op, &m[0], &m[1], &m[2], &m[3], &m[4], &m[5], &m[6], &m[7],
                          &m[8], &m[9], &m[10], &m[11], &oa, &oy, &ox)) return NULL;
    Py_buffer vp = {0}, va = {0}, vy = {0}, vx = {0};
    Py_ssize_t n;
    double lo[3] = {INFINITY, INFINITY, INFINITY}, hi[3] = {-INFINITY, -INFINITY, -INFINITY};
    int finite = 1;
    if (get_buf(op, &vp, "points", "d", 8, 0) || get_buf(oa, &va, "a", "f", 4, 1) || get_buf(oy, &vy, "y", "f", 4, 1)
        || get_buf(ox, &vx, "x", "f", 4, 1)) goto done;
    n = va.len / 4;
    if (vp.len != n * 24 || vy.len != va.len || vx.len != va.len) {
        PyErr_SetString(PyExc_ValueError, "project: points must be (N, 3) float64 and a, y, x N float32");
    } else {
        const double *p = (const double *)vp.buf;
        float *col[3] = {(float *)va.buf, (float *)vy.buf, (float *)vx.buf};
        Py_BEGIN_ALLOW_THREADS
        for (Py_ssize_t i = 0; i < n; i++) {
            double px = p[3 * i], py = p[3 * i + 1], pz = p[3 * i + 2];
            for (int r = 0; r < 3; r++) {
                float v = (float)(m[4 * r] * px + m[4 * r + 1] * py + m[4 * r + 2] * pz + m[4 * r + 3]);
                col[r][i] = v;
                lo[r] = v < lo[r] ? v : lo[r];
                hi[r] = v > hi[r] ? v : hi[r];
            }
            finite &= isfinite(px) && isfinite(py) && isfinite(pz);
        }
        Py_END_ALLOW_THREADS
    }
done:
    PyBuffer_Release(&vp); PyBuffer_Release(&va); PyBuffer_Release(&vy); PyBuffer_Release(&vx);
    if (PyErr_Occurred()) return NULL;
    if (!finite) for (int r = 0; r < 3; r++) lo[r] = hi[r] = NAN;
    return Py_BuildValue("dddddd", lo[0], hi[0], lo[1], hi[1], lo[2], hi[2]);
}

/* scale_splat(F or None, cols, y, x, a, step, sy, oy, sx, ox, sa, oa, far[, rec]): in place
 * y = y sy + oy, x = x sx + ox, a = a sa + oa (float32, two roundings each, as numpy's in-place
 * passes), then the splat into the uint16 grid F (filled with ``far`` by the caller; see put)
 * unless None, keeping each cell's apex record in rec (a uint32 per cell, filled with
 * 0xFFFFFFFF by the caller: pack_apex) unless None. */
static PyObject *scale_splat(PyObject *self, PyObject *args) {
    PyObject *ob, *oy, *ox, *oa, *orec = Py_None;
    Py_ssize_t cols;
    float s, k[6], far;
    if (!PyArg_ParseTuple(args, "OnOOOffffffff|O", &ob, &cols, &oy, &ox, &oa, &s, &k[0], &k[1], &k[2], &k[3], &k[4],
                          &k[5], &far, &orec)) return NULL;
    Py_buffer vb = {0}, vy = {0}, vx = {0}, va = {0}, vr = {0};
    int has_buf = ob != Py_None, has_rec = orec != Py_None && ob != Py_None;
    Py_ssize_t n, size, bad = -1;
    if ((has_buf && get_buf(ob, &vb, "F", "H", 2, 1)) || (has_rec && get_buf(orec, &vr, "rec", "I", 4, 1))
        || get_buf(oy, &vy, "y", "f", 4, 1) || get_buf(ox, &vx, "x", "f", 4, 1) || get_buf(oa, &va, "a", "f", 4, 1))
        goto done;
    if (has_rec && vr.len != 2 * vb.len) {
        PyErr_SetString(PyExc_ValueError, "scale_splat: rec must hold a uint32 per cell of F");
        goto done;
    }
    n = va.len / 4, size = has_buf ? vb.len / 2 : 0;
    if (vy.len != va.len || vx.len != va.len || (has_buf && (cols < 2 || size % cols || size / cols < 2
                                                              || size >= (1 << 24) || !(far >= 0.0f && far <= 65535.0f)))) {
        PyErr_SetString(PyExc_ValueError,
                        "scale_splat: y, x and a must have one length; F rows x cols >= 2x2, < 2^24; 0 <= far <= 65535");
    } else {
        float *y = (float *)vy.buf, *x = (float *)vx.buf, *a = (float *)va.buf;
        uint16_t *codes = has_buf ? (uint16_t *)vb.buf : NULL;
        uint32_t *rec = has_rec ? (uint32_t *)vr.buf : NULL;
        Py_ssize_t rows = has_buf ? size / cols : 0;
        Py_BEGIN_ALLOW_THREADS
        for (Py_ssize_t i0 = 0; i0 < n && bad < 0; i0 += 4096) {  /* scale a block, splat it while in L1 */
            Py_ssize_t i1 = i0 + 4096 < n ? i0 + 4096 : n, i = i0;
            for (Py_ssize_t j = i0; j < i1; j++) {
                float v = y[j] * k[0]; y[j] = v + k[1];
                v = x[j] * k[2]; x[j] = v + k[3];
                v = a[j] * k[4]; a[j] = v + k[5];
            }
            if (!has_buf) continue;
#ifdef __SSE2__
            for (; i + 4 <= i1; i += 4)
                if (!splat_four(NULL, codes, far, rec, rows, cols, y + i, x + i, a + i, s)) break;
#endif
            for (; i < i1; i++)
                if (!splat_one(NULL, codes, far, rec, rows, cols, y[i], x[i], a[i], s)) { bad = i; break; }
        }
        Py_END_ALLOW_THREADS
        if (bad >= 0)
            PyErr_Format(PyExc_IndexError, "splat: point %zd at (y %g, x %g) falls outside the %zd x %zd grid",
                         bad, (double)y[bad], (double)x[bad], rows, cols);
    }
done:
    PyBuffer_Release(&vy); PyBuffer_Release(&vx); PyBuffer_Release(&va); PyBuffer_Release(&vb); PyBuffer_Release(&vr);
    if (PyErr_Occurred()) return NULL;
    Py_RETURN_NONE;
}

/* chamfer(F, rows, cols, c1, c2, c5, passes, tmp): envelope._chamfer in C, bit for bit: each
 * pass reads the pass's starting values (Jacobi; a copy in tmp) and lowers every cell inside the
 * BORDER of 2 by its axis, diagonal and knight neighbours plus their step costs (uint16, which
 * code_unit keeps from wrapping); the border stays as it is. Plain loops over restrict rows,
 * which the compiler vectorises, in one sweep instead of ~12 numpy passes. */
#if defined(__GNUC__) && defined(__x86_64__) && !defined(__clang__)
__attribute__((target_clones("avx2", "default")))  /* 16 cells an instruction where the CPU has AVX2 */
#endif
static void chamfer_pass(uint16_t *restrict F, const uint16_t *restrict o, Py_ssize_t rows, Py_ssize_t cols,
                         uint16_t c1, uint16_t c2, uint16_t c5) {
    for (Py_ssize_t r = 2; r < rows - 2; r++) {
        const uint16_t *o0 = o + (r - 2) * cols, *o1 = o0 + cols, *o2 = o1 + cols, *o3 = o2 + cols, *o4 = o3 + cols;
        uint16_t *f = F + r * cols;
        for (Py_ssize_t c = 2; c < cols - 2; c++) {
            uint16_t t, v = o2[c];
            uint16_t ax = o1[c] < o3[c] ? o1[c] : o3[c], h = o2[c - 1] < o2[c + 1] ? o2[c - 1] : o2[c + 1];
            t = (uint16_t)((ax < h ? ax : h) + c1); v = t < v ? t : v;
            uint16_t d1 = o1[c - 1] < o1[c + 1] ? o1[c - 1] : o1[c + 1], d3 = o3[c - 1] < o3[c + 1] ? o3[c - 1] : o3[c + 1];
            t = (uint16_t)((d1 < d3 ? d1 : d3) + c2); v = t < v ? t : v;
            uint16_t k1 = o1[c - 2] < o1[c + 2] ? o1[c - 2] : o1[c + 2], k3 = o3[c - 2] < o3[c + 2] ? o3[c - 2] : o3[c + 2];
            uint16_t k0 = o0[c - 1] < o0[c + 1] ? o0[c - 1] : o0[c + 1], k4 = o4[c - 1] < o4[c + 1] ? o4[c - 1] : o4[c + 1];
            uint16_t ka = k1 < k3 ? k1 : k3, kb = k0 < k4 ? k0 : k4;
            t = (uint16_t)((ka < kb ? ka : kb) + c5); v = t < v ? t : v;
            f[c] = v;
        }
    }
}

static PyObject *chamfer(PyObject *self, PyObject *args) {
    PyObject *oF, *ot;
    Py_ssize_t rows, cols;
    int c1, c2, c5, passes;
    if (!PyArg_ParseTuple(args, "OnniiiiO", &oF, &rows, &cols, &c1, &c2, &c5, &passes, &ot)) return NULL;
    Py_buffer vF = {0}, vt = {0};
    if (get_buf(oF, &vF, "F", "H", 2, 1) || get_buf(ot, &vt, "tmp", "H", 2, 1)) goto done;
    if (rows < 5 || cols < 5 || vF.len != 2 * rows * cols || vt.len < vF.len || c1 < 0 || c2 < 0 || c5 < 0
        || c1 > 65535 || c2 > 65535 || c5 > 65535) {
        PyErr_SetString(PyExc_ValueError, "chamfer: F rows x cols >= 5x5, tmp at least as large, costs in 0..65535");
    } else {
        uint16_t *F = (uint16_t *)vF.buf, *t = (uint16_t *)vt.buf;
        Py_BEGIN_ALLOW_THREADS
        for (int p = 0; p < passes; p++) {
            memcpy(t, F, (size_t)vF.len);
            chamfer_pass(F, t, rows, cols, (uint16_t)c1, (uint16_t)c2, (uint16_t)c5);
        }
        Py_END_ALLOW_THREADS
    }
done:
    PyBuffer_Release(&vF); PyBuffer_Release(&vt);
    if (PyErr_Occurred()) return NULL;
    Py_RETURN_NONE;
}

/* exact_hits(a, w1, w2, labels or None, key, cell_order, first, per, ny, i0, i1, tan_t, gap, out):
 * visibility._exact_from_coords's pair test in C: for each point q in [i0, i1) of the a-sorted
 * arrays (float64), its candidates are the points of the 3x3 cells around key[q] (cell_order,
 * first, per: a counting sort of key over [0, i1)); out[q] = 1 when one of them hides it,
 * da = a_q - a_s - gap > 0 and dw^2 < (tan_t da)^2 (and another label, unless q's is < 0): the
 * reference's arithmetic in the same order (no FMA), so the same answer, without the numpy
 * repeat / gather arrays of every candidate pair, and stopping at the first hit. */
static PyObject *exact_hits(PyObject *self, PyObject *args) {
    PyObject *oa, *o1, *o2, *ol, *ok, *oc, *of, *op, *oo;
    Py_ssize_t ny, i0, i1;
    double tan_t, gap;
    if (!PyArg_ParseTuple(args, "OOOOOOOOnnnddO", &oa, &o1, &o2, &ol, &ok, &oc, &of, &op, &ny, &i0, &i1, &tan_t,
                          &gap, &oo)) return NULL;
    Py_buffer va = {0}, v1 = {0}, v2 = {0}, vl = {0}, vk = {0}, vc = {0}, vf = {0}, vp = {0}, vo = {0};
    int has_lab = ol != Py_None;
    if (get_buf(oa, &va, "a", "d", 8, 0) || get_buf(o1, &v1, "w1", "d", 8, 0) || get_buf(o2, &v2, "w2", "d", 8, 0)
        || (has_lab && get_buf(ol, &vl, "labels", "l", 8, 0)) || get_buf(ok, &vk, "key", "l", 8, 0)
        || get_buf(oc, &vc, "cell_order", "l", 8, 0) || get_buf(of, &vf, "first", "l", 8, 0)
        || get_buf(op, &vp, "per", "l", 8, 0) || get_buf(oo, &vo, "out", "?", 1, 1)) goto done;
    {
        Py_ssize_t n = va.len / 8, cells = vf.len / 8;
        if (v1.len != va.len || v2.len != va.len || (has_lab && vl.len != va.len) || vo.len != n || i0 < 0
            || i1 > n || i0 > i1 || vk.len < 8 * i1 || vc.len != 8 * i1 || vp.len != vf.len || ny < 3) {
            PyErr_SetString(PyExc_ValueError, "exact_hits: inconsistent array lengths or slab bounds");
            goto done;
        }
        const double *a = (const double *)va.buf, *w1 = (const double *)v1.buf, *w2 = (const double *)v2.buf;
        const long *lab = has_lab ? (const long *)vl.buf : NULL, *key = (const long *)vk.buf;
        const long *order = (const long *)vc.buf, *first = (const long *)vf.buf, *per = (const long *)vp.buf;
        unsigned char *out = (unsigned char *)vo.buf;
        int bad = 0;
        Py_BEGIN_ALLOW_THREADS
        for (Py_ssize_t q = i0; q < i1 && !bad; q++) {
            int hit = 0;
            for (int dx = -1; dx <= 1 && !hit; dx++) {
                for (int dy = -1; dy <= 1 && !hit; dy++) {
                    long k = key[q] + dx * ny + dy;
                    if (k < 0 || k >= cells) { bad = 1; break; }
                    for (long j = first[k], e = first[k] + per[k]; j < e; j++) {
                        long sidx = order[j];
                        double da = a[q] - a[sidx] - gap;
                        double e1 = w1[q] - w1[sidx], e2 = w2[q] - w2[sidx];
                        double dw2 = e1 * e1 + e2 * e2, r = tan_t * da;
                        if (da > 0 && dw2 < r * r && (!lab || lab[q] < 0 || lab[q] != lab[sidx])) { hit = 1; break; }
                    }
                }
            }
            if (hit) out[q] = 1;
        }
        Py_END_ALLOW_THREADS
        if (bad) PyErr_SetString(PyExc_IndexError, "exact_hits: a neighbour cell falls outside the cell table");
    }
done:
    PyBuffer_Release(&va); PyBuffer_Release(&v1); PyBuffer_Release(&v2); PyBuffer_Release(&vl);
    PyBuffer_Release(&vk); PyBuffer_Release(&vc); PyBuffer_Release(&vf); PyBuffer_Release(&vp);
    PyBuffer_Release(&vo);
    if (PyErr_Occurred()) return NULL;
    Py_RETURN_NONE;
}

static PyMethodDef methods[] = {
    {"splat", splat, METH_VARARGS, "splat(buf, cols, y, x, a, step): min-scatter exact cone values at 4 corners"},
    {"chamfer", chamfer, METH_VARARGS, "chamfer(F, rows, cols, c1, c2, c5, passes, tmp): envelope._chamfer"},
    {"exact_hits", exact_hits, METH_VARARGS, "exact_hits(a, w1, w2, labels, key, cell_order, first, per, ny, i0, i1,"
     " tan_t, gap, out): the exact path's pair test"},
    {"project", project, METH_VARARGS, "project(points, m0..m11, a, y, x) -> extremes of a, y, x"},
    {"scale_splat", scale_splat, METH_VARARGS, "scale_splat(F|None, cols, y, x, a, step, sy, oy, sx, ox, sa, oa, far[, rec])"},
    {"bilinear_less", bilinear_less, METH_VARARGS,
     "bilinear_less(F, rows, cols, x, y, a, thr, out[, rec, step, thr_exact]): out = bilinear(F) < a - thr,"
     " or the apex record of its cell hides the point"},
    {NULL, NULL, 0, NULL}};

static struct PyModuleDef module = {PyModuleDef_HEAD_INIT, "_kernels", NULL, -1, methods, NULL, NULL, NULL, NULL};

PyMODINIT_FUNC PyInit__kernels(void) { return PyModule_Create(&module); }
