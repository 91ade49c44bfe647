/* Hand-written C reference loops of the SMC closed loop (the yardstick of benchmarks/c_reference.py).
 *
 * The maths of sosmc's held-control loop on the lawnmower scenarios (docs/uncertainty.md, docs/control.md,
 * docs/numerics.md), written again in C99 from the equations, not generated from the package:
 *   - smc_run_scalar_libm, smc_run_scalar_poly: one run, libm sin/cos/tanh or the polynomial ones;
 *   - smc_run_batch:  B runs (B a multiple of LANES), structure of arrays with the run innermost, tiles of
 *                     LANES runs stepped together, every number of the model a GCC vector of LANES doubles
 *                     (each operation a lane loop the compiler emits as vector instructions; inline
 *                     polynomial sin/cos/tanh), OpenMP over the tiles;
 * (A single `omp simd` loop over the lanes around the whole step was tried first: gcc 12 left it scalar,
 * its private arrays not scalarised.)
 *   - lawnmower_table: the reference table eta_d, eta_d', nu_d, nu_d' (the yaw series by Clenshaw).
 * Float64 throughout; C99 plus GCC's vector extension (gcc, clang).  The Delta C pattern comes from dc_pattern.h (written by c_reference.py from the
 * uncertainty's non-zero pattern), a list of DC(i, slot, j, k) terms: out_i += (T_slot nu_k) nu_j.
 */
#include <math.h>
#include <stdint.h>
#include <string.h>
#ifdef _OPENMP
#include <omp.h>
#endif

#include "dc_pattern.h" /* defines DC_N (number of terms, >= 1 slot) and DC_LIST(X) */

/* small fixed loops unrolled before the vectoriser sees the lane loop */
#define UNROLL _Pragma("GCC unroll 32")

#ifndef LANES
#define LANES 8
#endif

typedef struct {
    double mass, rG[3], I[3][3], MA[6][6], DL[6][6], dq[6], W, Bf, rB[3], g0, B[5][5];
    /* derived: the nominal M = M_RB + M_A and the nominal restoring constants */
    double Mn[6][6], net0, mx0, my0, mz0;
} Veh;

#define UNC_FIELDS (28 + DC_N)

typedef struct {
    double K[5][5], A[5][5], S1[5][5], S2[5][5], lam[5], half_gamma, h;
} Ctrl;

/* the flat layouts the Python side packs (c_reference.py) */
static void veh_from(const double *p, Veh *V)
{
    memset(V, 0, sizeof *V);
    V->mass = *p++;
    UNROLL
    for (int i = 0; i < 3; i++) V->rG[i] = *p++;
    UNROLL
    for (int i = 0; i < 3; i++)
        UNROLL
        for (int j = 0; j < 3; j++) V->I[i][j] = *p++;
    UNROLL
    for (int i = 0; i < 6; i++)
        UNROLL
        for (int j = 0; j < 6; j++) V->MA[i][j] = *p++;
    UNROLL
    for (int i = 0; i < 6; i++)
        UNROLL
        for (int j = 0; j < 6; j++) V->DL[i][j] = *p++;
    UNROLL
    for (int i = 0; i < 6; i++) V->dq[i] = *p++;
    V->W = *p++;
    V->Bf = *p++;
    UNROLL
    for (int i = 0; i < 3; i++) V->rB[i] = *p++;
    V->g0 = *p++;
    UNROLL
    for (int i = 0; i < 5; i++)
        UNROLL
        for (int j = 0; j < 5; j++) V->B[i][j] = *p++;
    /* nominal M_RB(m, r_G, I_o) + M_A, entry by entry as in the plant */
    const double m = V->mass, *rG = V->rG;
    const double S[3][3] = {{0.0, -rG[2], rG[1]}, {rG[2], 0.0, -rG[0]}, {-rG[1], rG[0], 0.0}};
    UNROLL
    for (int i = 0; i < 6; i++)
        UNROLL
        for (int j = 0; j < 6; j++) V->Mn[i][j] = V->MA[i][j];
    UNROLL
    for (int i = 0; i < 3; i++) {
        V->Mn[i][i] = m + V->Mn[i][i];
        UNROLL
        for (int j = 0; j < 3; j++) {
            if (i != j) {
                V->Mn[i][j + 3] = -(m * S[i][j]) + V->Mn[i][j + 3];
                V->Mn[i + 3][j] = m * S[i][j] + V->Mn[i + 3][j];
            }
            V->Mn[i + 3][j + 3] = V->I[i][j] + V->Mn[i + 3][j + 3];
        }
    }
    V->net0 = V->W - V->Bf;
    V->mx0 = rG[0] * V->W - V->rB[0] * V->Bf;
    V->my0 = rG[1] * V->W - V->rB[1] * V->Bf;
    V->mz0 = rG[2] * V->W - V->rB[2] * V->Bf;
}

static void ctrl_from(const double *p, double h, Ctrl *C)
{
    UNROLL
    for (int i = 0; i < 5; i++)
        UNROLL
        for (int j = 0; j < 5; j++) C->K[i][j] = *p++;
    UNROLL
    for (int i = 0; i < 5; i++)
        UNROLL
        for (int j = 0; j < 5; j++) C->A[i][j] = *p++;
    UNROLL
    for (int i = 0; i < 5; i++)
        UNROLL
        for (int j = 0; j < 5; j++) C->S1[i][j] = *p++;
    UNROLL
    for (int i = 0; i < 5; i++)
        UNROLL
        for (int j = 0; j < 5; j++) C->S2[i][j] = *p++;
    UNROLL
    for (int i = 0; i < 5; i++) C->lam[i] = *p++;
    C->half_gamma = 0.5 * *p++;
    C->h = h;
}

/* Delta C(nu) nu: out_i += (T nu_k) nu_j over the pattern (sosmc.model.plant.coriolis_force_deviation) */
#define DC_ONE(out, T, nu, i, s, j, k) out[i] = out[i] + T[s] * nu[k] * nu[j];
#define DC_TERMS(out, T, nu) DC_LIST(out, T, nu, DC_ONE)

/* ------------------------------------------------------------------ the scalar model (libm trig) */
#define FN(name) name##_libm
#define REAL double
#define ZERO 0.0
#define BC(x) (x)
#define ABS(x) fabs(x)
#define SINCOS(x, s, c) ((s) = sin(x), (c) = cos(x))
#define SIN(x) sin(x)
#define TANH(x) tanh(x)
#include "smc_model.h"
#undef FN
#undef REAL
#undef ZERO
#undef BC
#undef ABS
#undef SINCOS
#undef SIN
#undef TANH

/* ------------------------------------------------------------------ the tile type and its polynomial trig
 * A tile is LANES runs, each number of the model a GCC vector of LANES doubles (zmm on AVX-512, two ymm on
 * AVX2): every operation of the model is an elementwise lane loop the compiler emits as vector instructions.
 * sin/cos: fdlibm's Cody-Waite reduction by pi/2 (two steps, the tail kept) and FreeBSD's k_sin/k_cos
 * kernels; tanh: Cephes' rational form below 0.625, 1 - 2/(e^{2x} + 1) above with fdlibm's exp kernel.
 * All branches computed and blended. */
typedef double vd __attribute__((vector_size(8 * LANES), aligned(8 * LANES)));
typedef long long vi __attribute__((vector_size(8 * LANES), aligned(8 * LANES)));
static const vd VZERO = {0};
static const vi VIZERO = {0};
#define SELV(m, a, b) ((vd)(((vi)(a) & (m)) | ((vi)(b) & ~(m))))
#define VABS(x) ((vd)((vi)(x) & (VIZERO + 0x7fffffffffffffffLL)))

static const double RND = 6755399441055744.0; /* 1.5 * 2^52: x + RND - RND rounds x to an integer */

static inline __attribute__((always_inline)) void v_sincos(vd x, vd *s_out, vd *c_out)
{
    const double invpio2 = 6.36619772367581382433e-01, pio2_1 = 1.57079632673412561417e+00,
                 pio2_2 = 6.07710050630396597660e-11, pio2_2t = 2.02226624879595063154e-21;
    const vd kr = x * invpio2 + RND;
    const vd fn = kr - RND;
    const vi quad = (vi)kr & 3; /* the low bits of kr hold n (two's complement): n mod 4 */
    /* r = x - n pi/2 in two Cody-Waite steps (fdlibm's second step for a large cancellation, done always) */
    const vd t = x - fn * pio2_1;
    vd w = fn * pio2_2;
    const vd r = t - w;
    w = fn * pio2_2t - ((t - r) - w);
    const vd y0 = r - w, y1 = (r - y0) - w;
    /* k_sin(y0, y1, 1) */
    const double S1 = -1.66666666666666324348e-01, S2 = 8.33333333332248946124e-03,
                 S3 = -1.98412698298579493134e-04, S4 = 2.75573137070700676789e-06,
                 S5 = -2.50507602534068634195e-08, S6 = 1.58969099521155010221e-10;
    const vd z = y0 * y0, ww = z * z;
    vd rr = S2 + z * (S3 + z * S4) + z * ww * (S5 + z * S6);
    const vd vv = z * y0;
    const vd ks = y0 - ((z * (0.5 * y1 - vv * rr) - y1) - vv * S1);
    /* k_cos(y0, y1) */
    const double C1 = 4.16666666666666019037e-02, C2 = -1.38888888888741095749e-03,
                 C3 = 2.48015872894767294178e-05, C4 = -2.75573143513906633035e-07,
                 C5 = 2.08757232129817482790e-09, C6 = -1.13596475577881948265e-11;
    rr = z * (C1 + z * (C2 + z * C3)) + ww * ww * (C4 + z * (C5 + z * C6));
    const vd hz = 0.5 * z, one_hz = 1.0 - hz;
    const vd kc = one_hz + (((1.0 - one_hz) - hz) + (z * rr - y0 * y1));
    const vi q0 = quad == 0, q1 = quad == 1, q2 = quad == 2;
    *s_out = SELV(q0, ks, SELV(q1, kc, SELV(q2, -ks, -kc)));
    *c_out = SELV(q0, kc, SELV(q1, -ks, SELV(q2, -kc, ks)));
}

static inline __attribute__((always_inline)) vd v_sin(vd x)
{
    vd s, c;
    v_sincos(x, &s, &c);
    return s;
}

/* e^y for 1 <= y <= 45 (fdlibm e_exp.c: y = k ln2 + r, |r| <= ln2/2, Remez kernel, times 2^k by its bits) */
static inline __attribute__((always_inline)) vd v_exp_mid(vd y)
{
    const double invln2 = 1.44269504088896338700e+00, ln2HI = 6.93147180369123816490e-01,
                 ln2LO = 1.90821492927058770002e-10, P1 = 1.66666666666666019037e-01,
                 P2 = -2.77777777770155933842e-03, P3 = 6.61375632143793436117e-05,
                 P4 = -1.65339022054652515390e-06, P5 = 4.13813679705723846039e-08;
    const vd kr = y * invln2 + RND;
    const vd k = kr - RND;
    const vd hi = y - k * ln2HI, lo = k * ln2LO, r = hi - lo;
    const vd t = r * r;
    const vd c = r - t * (P1 + t * (P2 + t * (P3 + t * (P4 + t * P5))));
    const vd ey = 1.0 - ((lo - (r * c) / (2.0 - c)) - hi);
    const vd two_k = (vd)(((vi)kr + 1023) << 52); /* the low bits of kr hold k >= 0 */
    return ey * two_k;
}

static inline __attribute__((always_inline)) vd v_tanh(vd x)
{
    const double P0 = -9.64399179425052238628E-1, P1 = -9.92877231001918586564E1,
                 P2 = -1.61468768441708447952E3, Q0 = 1.12811678491632931402E2,
                 Q1 = 2.23548839060100448583E3, Q2 = 4.84406305325125486048E3;
    const vd ax = VABS(x);
    const vd s = x * x;
    const vd small = x + x * s * (((P0 * s + P1) * s + P2) / (((s + Q0) * s + Q1) * s + Q2));
    const vi lo = ax < 0.625, hi = ax > 22.0, neg = x < 0.0;
    const vd axc = SELV(lo, VZERO + 0.625, SELV(hi, VZERO + 22.0, ax)); /* tanh(22) = 1 in double */
    const vd big = 1.0 - 2.0 / (v_exp_mid(2.0 * axc) + 1.0);
    const vd sbig = SELV(hi, VZERO + 1.0, big);
    return SELV(lo, small, SELV(neg, -sbig, sbig));
}

/* ------------------------------------------------------------------ the tile model */
#define FN(name) name##_tile
#define REAL vd
#define ZERO VZERO
#define BC(x) (VZERO + (x))
#define ABS(x) VABS(x)
#define SINCOS(x, s, c) v_sincos((x), &(s), &(c))
#define SIN(x) v_sin(x)
#define TANH(x) v_tanh(x)
#include "smc_model.h"

#undef FN
#undef REAL
#undef ZERO
#undef BC
#undef ABS
#undef SINCOS
#undef SIN
#undef TANH

/* The scalar loop again with the polynomial trig of the tiles (one lane used): libm's tanh, through
   expm1, costs more here than the rest of the step. */
static inline __attribute__((always_inline)) void s_sincos(double x, double *s, double *c)
{
    vd vs, vc;
    v_sincos(VZERO + x, &vs, &vc);
    *s = vs[0];
    *c = vc[0];
}
#define FN(name) name##_poly
#define REAL double
#define ZERO 0.0
#define BC(x) (x)
#define ABS(x) fabs(x)
#define SINCOS(x, s, c) s_sincos((x), &(s), &(c))
#define SIN(x) (v_sin(VZERO + (x))[0])
#define TANH(x) (v_tanh(VZERO + (x))[0])
#include "smc_model.h"

static const double THETA_LIMIT = 1.5533430342749532; /* radians(89) */

static inline int valid_libm(const double *x)
{
    int ok = 1;
    for (int i = 0; i < 10; i++) ok &= (x[i] - x[i] == 0.0); /* finite */
    return ok & (fabs(x[8]) < THETA_LIMIT);
}

static inline __attribute__((always_inline)) vi valid_tile(const vd *x)
{
    vi ok = (x[0] - x[0]) == 0.0;
    UNROLL
    for (int i = 1; i < 10; i++) ok &= (x[i] - x[i]) == 0.0; /* finite */
    return ok & (VABS(x[8]) < THETA_LIMIT);
}

static void unc_libm(const double *p, Unc_libm *U)
{
    U->amp = *p++;
    U->freq = *p++;
    for (int i = 0; i < 6; i++) U->payload[i] = *p++;
    U->dm = *p++;
    for (int i = 0; i < 3; i++) U->drG[i] = *p++;
    for (int i = 0; i < 3; i++) U->dI[i] = *p++;
    for (int i = 0; i < 6; i++) U->dMA[i] = *p++;
    for (int i = 0; i < 6; i++) U->dq[i] = *p++;
    U->dres = *p++;
    for (int i = 0; i < DC_N; i++) U->dc[i] = *p++;
}

/* field ``fld`` of the tile's LANES runs, from the UNC_FIELDS x B array */
static inline vd load_lanes(const double *p)
{
    vd v;
    memcpy(&v, p, sizeof v);
    return v;
}

static void unc_tile(const double *unc, long B, long base, Unc_tile *U)
{
    int o = 0;
#define NEXT load_lanes(unc + (long)(o++) * B + base)
    U->amp = NEXT;
    U->freq = NEXT;
    for (int i = 0; i < 6; i++) U->payload[i] = NEXT;
    U->dm = NEXT;
    for (int i = 0; i < 3; i++) U->drG[i] = NEXT;
    for (int i = 0; i < 3; i++) U->dI[i] = NEXT;
    for (int i = 0; i < 6; i++) U->dMA[i] = NEXT;
    for (int i = 0; i < 6; i++) U->dq[i] = NEXT;
    U->dres = NEXT;
    for (int i = 0; i < DC_N; i++) U->dc[i] = NEXT;
#undef NEXT
}

/* ------------------------------------------------------------------ the exported functions */
int smc_lanes(void) { return LANES; }
int smc_unc_fields(void) { return UNC_FIELDS; }

/* One run.  ref: (n_steps + 1) x 20 rows [eta_d, eta_d', nu_d, nu_d'].  Returns the effort sum f'f h;
   x_out: the final state; *fail_step: the failing step + 1 (0: none; the state before it kept).
   SUFFIX: libm (libm's trig) or poly (the tiles' polynomial trig, one lane); Unc_poly has Unc_libm's layout. */
#define SCALAR_RUN(SUFFIX)                                                                                      \
    double smc_run_scalar_##SUFFIX(const double *veh, const double *unc, const double *ctrl, const double *ref, \
                                   const double *x0, double h, long n_steps, double *x_out, long *fail_step)    \
    {                                                                                                          \
        Veh V;                                                                                                 \
        Ctrl C;                                                                                                \
        Unc_##SUFFIX U;                                                                                        \
        veh_from(veh, &V);                                                                                     \
        ctrl_from(ctrl, h, &C);                                                                                \
        unc_libm(unc, (Unc_libm *)&U);                                                                         \
        double x[10], xn[10], effort = 0.0;                                                                    \
        memcpy(x, x0, sizeof x);                                                                               \
        *fail_step = 0;                                                                                        \
        for (long k = 0; k < n_steps; k++) {                                                                   \
            effort += step_##SUFFIX(&V, &U, &C, k, x, ref + 20 * k, xn);                                       \
            if (!valid_libm(xn)) {                                                                             \
                *fail_step = k + 1;                                                                            \
                break;                                                                                         \
            }                                                                                                  \
            memcpy(x, xn, sizeof x);                                                                           \
        }                                                                                                      \
        memcpy(x_out, x, sizeof x);                                                                            \
        return effort;                                                                                         \
    }
SCALAR_RUN(libm)
SCALAR_RUN(poly)

/* B runs (B % LANES == 0).  unc: UNC_FIELDS x B (run innermost); x0: 10 (shared); outputs effort (B),
   x_out: 10 x B, fail_step (B; 0: none, else the failing step + 1: the state held, the effort counted up
   to and with that step, as sosmc does).  threads <= 0: OpenMP's default. */
void smc_run_batch(const double *veh, const double *unc, long B, const double *ctrl, const double *ref,
                   const double *x0, double h, long n_steps, int threads, double *effort, double *x_out,
                   long *fail_step)
{
    Veh V;
    Ctrl C;
    veh_from(veh, &V);
    ctrl_from(ctrl, h, &C);
    const long tiles = B / LANES;
#ifdef _OPENMP
    if (threads <= 0) threads = omp_get_max_threads();
#pragma omp parallel for schedule(static) num_threads(threads)
#endif
    for (long tile = 0; tile < tiles; tile++) {
        const long base = tile * LANES;
        Unc_tile U;
        unc_tile(unc, B, base, &U);
        vd x[10], xn[10], eff = VZERO, fs = VZERO;
        for (int i = 0; i < 10; i++) x[i] = VZERO + x0[i];
        for (long k = 0; k < n_steps; k++) {
            const vd ff = step_tile(&V, &U, &C, k, x, ref + 20 * k, xn);
            const vi live = fs == 0.0;
            eff = SELV(live, eff + ff, eff);
            const vi ok = live & valid_tile(xn);
            fs = SELV(live & ~ok, VZERO + (double)(k + 1), fs);
            UNROLL
            for (int i = 0; i < 10; i++) x[i] = SELV(ok, xn[i], x[i]);
        }
        for (int l = 0; l < LANES; l++) {
            effort[base + l] = eff[l];
            fail_step[base + l] = (long)fs[l];
            for (int i = 0; i < 10; i++) x_out[i * B + base + l] = x[i][l];
        }
    }
}

/* The lawn-mower reference at t = k h, k = 0..n_steps (docs/scenarios.md): rows of 20 doubles
   [eta_d, eta_d', nu_d, nu_d'] on the free DOFs (x y z theta psi; u v w q r).  params = [W, S, depth];
   psi_d = sum_n a_n sin(n t / 20) and its derivatives by Clenshaw's recurrence (coefficients a_n, n a_n,
   n^2 a_n); nu_d = R(psi)' eta_d' (phi = theta = 0), nu_d' = R' eta_d'' + psi' [v_d, -u_d, ...]. */
int lawnmower_table(const double *params, long n_terms, const double *a, double h, long n_steps, double *out)
{
    const double W = params[0], S = params[1], depth = params[2];
    for (long k = 0; k <= n_steps; k++) {
        const double t = (double)k * h, th = t / 20.0, c = cos(th), s = sin(th);
        double b1[3] = {0, 0, 0}, b2[3] = {0, 0, 0};
        for (long n = n_terms; n >= 1; n--) {
            const double an[3] = {a[n - 1], (double)n * a[n - 1], (double)n * (double)n * a[n - 1]};
            UNROLL
            for (int j = 0; j < 3; j++) {
                const double b0 = an[j] + 2.0 * c * b1[j] - b2[j];
                b2[j] = b1[j];
                b1[j] = b0;
            }
        }
        const double psi = b1[0] * s, psi_d = (b1[1] * c - b2[1]) * 0.05, psi_dd = -(b1[2] * s) * 0.05 * 0.05;
        const double x = 2.5 * sin(0.1 * t) + 0.25 * (S / 15.0) * t, y = 0.5 * W * cos(0.05 * t);
        const double xd = 0.25 * cos(0.1 * t) + 0.25 * (S / 15.0), yd = -0.025 * W * sin(0.05 * t);
        const double xdd = -0.025 * sin(0.1 * t), ydd = -0.00125 * W * cos(0.05 * t);
        const double cp = cos(psi), sp = sin(psi);
        const double u = cp * xd + sp * yd, v = -sp * xd + cp * yd;
        double *o = out + 20 * k;
        const double row[20] = {x, y, depth, 0.0, psi,       xd, yd, 0.0, 0.0, psi_d,
                                u, v, 0.0, 0.0, psi_d,        cp * xdd + sp * ydd + psi_d * v,
                                -sp * xdd + cp * ydd - psi_d * u, 0.0, 0.0, psi_dd};
        memcpy(o, row, sizeof row);
    }
    return 0;
}
