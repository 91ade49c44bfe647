/* The closed-loop step of the SMC on the uncertain plant (docs/uncertainty.md, docs/control.md), one vehicle.
 *
 * Included twice by smc_loop.c: once with the libm trig (the scalar loop) and once with the
 * inline polynomial trig (the SIMD lane body).  Before including, define
 *   FN(name)            the suffixed function name,
 *   REAL                the per-run number type (double, or a GCC vector of LANES doubles: one tile),
 *   ZERO, BC(x)         REAL zero, a shared double as a REAL,
 *   ABS(x), SINCOS(x, s, c) (s = sin x, c = cos x), SIN(x), TANH(x) on REAL.
 *
 * Written for the 5 free DOFs (u, v, w, q, r; x, y, z, theta, psi): roll locked, so phi = p = 0 and
 * every term they multiply is left out by hand (as sosmc's trace leaves out its static zeros).
 * The order of the floating-point operations follows sosmc/model/_components.py term by term, so the
 * two agree to rounding.  Full 6-vectors are indexed u v w p q r = 0..5; the state x is
 * [u v w q r | x y z theta psi].
 */

/* The derivative x' = [M^-1 (B f - n); J(eta) nu] of the uncertain plant at time t. */
typedef struct {
    REAL amp, freq, payload[6], dm, drG[3], dI[3], dMA[6], dq[6], dres, dc[DC_N];
} FN(Unc);

static inline __attribute__((always_inline)) void FN(plant)(const Veh *V, const FN(Unc) *U, double t,
                                                           const REAL *x, const REAL *f, REAL *dx)
{
    const REAL u = x[0], v = x[1], w = x[2], q = x[3], r = x[4];
    const REAL th = x[8], psi = x[9];
    const REAL e = U->amp * ABS(SIN(U->freq * t));
    const REAL m = V->mass + U->dm * e;
    REAL rG[3], Ic[3], MA[6], dq[6];
    UNROLL
    for (int i = 0; i < 3; i++) rG[i] = V->rG[i] + U->drG[i] * e;
    UNROLL
    for (int i = 0; i < 3; i++) Ic[i] = V->I[i][i] + U->dI[i] * e;
    UNROLL
    for (int i = 0; i < 6; i++) MA[i] = V->MA[i][i] + U->dMA[i] * e;
    UNROLL
    for (int i = 0; i < 6; i++) dq[i] = V->dq[i] + U->dq[i];
    const REAL W = V->W + U->dm * e * V->g0;

    /* M_c = M_RB(m, r_G, I_o) + M_A + diag(dM_A) e (Fossen Eq. 3.44); entry by entry as sosmc adds them */
    const REAL S[3][3] = {{ZERO, -rG[2], rG[1]}, {rG[2], ZERO, -rG[0]}, {-rG[1], rG[0], ZERO}};
    REAL M[6][6];
    UNROLL
    for (int i = 0; i < 6; i++)
        UNROLL
        for (int j = 0; j < 6; j++) M[i][j] = (i == j) ? MA[i] : BC(V->MA[i][j]);
    UNROLL
    for (int i = 0; i < 3; i++) {
        M[i][i] = m + M[i][i];
        UNROLL
        for (int j = 0; j < 3; j++) {
            if (i != j) {
                M[i][j + 3] = -(m * S[i][j]) + M[i][j + 3];
                M[i + 3][j] = m * S[i][j] + M[i + 3][j];
            }
            M[i + 3][j + 3] = (i == j ? Ic[i] : BC(V->I[i][j])) + M[i + 3][j + 3];
        }
    }

    /* a = M_c nu (nu_p = 0), C(nu) nu = [nu2 x a1; nu1 x a1 + nu2 x a2] (Fossen Eq. 6.43) */
    REAL a[6];
    UNROLL
    for (int i = 0; i < 6; i++) a[i] = (((M[i][0] * u + M[i][1] * v) + M[i][2] * w) + M[i][4] * q) + M[i][5] * r;
    REAL n[6];
    n[0] = q * a[2] - r * a[1];
    n[1] = r * a[0];
    n[2] = -(q * a[0]);
    n[3] = ZERO;
    n[4] = (w * a[0] - u * a[2]) + r * a[3];
    n[5] = (u * a[1] - v * a[0]) + (-(q * a[3]));

    /* Delta C(nu) nu over the non-zero pattern (terms with p dropped), then D nu, g, Delta g */
    REAL dc[6] = {ZERO, ZERO, ZERO, ZERO, ZERO, ZERO};
    const REAL nuf[6] = {u, v, w, ZERO, q, r};
    DC_TERMS(dc, U->dc, nuf)
    REAL sth, cth, spsi, cpsi;
    SINCOS(th, sth, cth);
    SINCOS(psi, spsi, cpsi);
    const REAL net = W - V->Bf;
    const REAL mx = rG[0] * W - V->rB[0] * V->Bf, my = rG[1] * W - V->rB[1] * V->Bf,
                 mz = rG[2] * W - V->rB[2] * V->Bf;
    const REAL g[6] = {net * sth, ZERO, -(net * cth), ZERO, mz * sth + mx * cth, -(my * sth)};
    const REAL extra4 = U->dres * sth;
    const int FR[5] = {0, 1, 2, 4, 5};
    REAL rhs[5];
    UNROLL
    for (int ii = 0; ii < 5; ii++) {
        const int i = FR[ii];
        const REAL damp = ((((V->DL[i][0] * u + V->DL[i][1] * v) + V->DL[i][2] * w) + V->DL[i][4] * q)
                             + V->DL[i][5] * r) + dq[i] * ABS(nuf[i]) * nuf[i];
        REAL ni = ((n[i] + dc[i]) + damp) + g[i];
        if (i == 4) ni = ni + extra4;
        const REAL bf = (((V->B[ii][0] * f[0] + V->B[ii][1] * f[1]) + V->B[ii][2] * f[2]) + V->B[ii][3] * f[3])
                          + V->B[ii][4] * f[4];
        rhs[ii] = bf - ni;
    }

    /* M (free rows and columns) with the payload on the diagonal; Gaussian elimination without pivoting
       (sosmc.model._components.solve_spd) */
    REAL A[5][5];
    UNROLL
    for (int ii = 0; ii < 5; ii++)
        UNROLL
        for (int jj = 0; jj < 5; jj++) A[ii][jj] = M[FR[ii]][FR[jj]];
    UNROLL
    for (int ii = 0; ii < 5; ii++) A[ii][ii] = A[ii][ii] + U->payload[FR[ii]] * e;
    UNROLL
    for (int k = 0; k < 5; k++) {
        const REAL inv = 1.0 / A[k][k];
        UNROLL
        for (int i = k + 1; i < 5; i++) {
            const REAL fac = A[i][k] * inv;
            UNROLL
            for (int j = k + 1; j < 5; j++) A[i][j] = A[i][j] - fac * A[k][j];
            rhs[i] = rhs[i] - fac * rhs[k];
        }
    }
    UNROLL
    for (int i = 4; i >= 0; i--) {
        REAL acc = rhs[i];
        UNROLL
        for (int j = i + 1; j < 5; j++) acc = acc - A[i][j] * dx[j];
        dx[i] = acc / A[i][i];
    }

    /* eta' = J(eta) nu with phi = 0: R(psi, theta) nu1 and [q, r / cos theta] */
    dx[5] = ((cpsi * cth) * u + (-spsi) * v) + (cpsi * sth) * w;
    dx[6] = ((spsi * cth) * u + cpsi * v) + (sth * spsi) * w;
    dx[7] = (-sth) * u + cth * w;
    dx[8] = q;
    dx[9] = r / cth;
}

/* f_SMC = f1 + f2 + f3 (Eq. 16-19) on the nominal model; rp = [eta_d, eta_d', nu_d, nu_d'] (free DOFs). */
static inline __attribute__((always_inline)) void FN(smc)(const Veh *V, const Ctrl *C, const REAL *x,
                                                         const double *rp, REAL *f)
{
    const REAL u = x[0], v = x[1], w = x[2], q = x[3], r = x[4];
    const REAL th = x[8], psi = x[9];
    const double *eta_d = rp, *eta_dot_d = rp + 5, *nu_d = rp + 10, *nu_dot_d = rp + 15;
    REAL a[6];
    UNROLL
    for (int i = 0; i < 6; i++)
        a[i] = (((V->Mn[i][0] * u + V->Mn[i][1] * v) + V->Mn[i][2] * w) + V->Mn[i][4] * q) + V->Mn[i][5] * r;
    REAL n[6];
    n[0] = q * a[2] - r * a[1];
    n[1] = r * a[0];
    n[2] = -(q * a[0]);
    n[3] = ZERO;
    n[4] = (w * a[0] - u * a[2]) + r * a[3];
    n[5] = (u * a[1] - v * a[0]) + (-(q * a[3]));
    REAL sth, cth, spsi, cpsi;
    SINCOS(th, sth, cth);
    SINCOS(psi, spsi, cpsi);
    const REAL g[6] = {V->net0 * sth, ZERO, -(V->net0 * cth), ZERO, V->mz0 * sth + V->mx0 * cth, -(V->my0 * sth)};
    const REAL nuf[6] = {u, v, w, ZERO, q, r};
    const int FR[5] = {0, 1, 2, 4, 5};
    REAL nn[5];
    UNROLL
    for (int ii = 0; ii < 5; ii++) {
        const int i = FR[ii];
        const REAL damp = ((((V->DL[i][0] * u + V->DL[i][1] * v) + V->DL[i][2] * w) + V->DL[i][4] * q)
                             + V->DL[i][5] * r) + V->dq[i] * ABS(nuf[i]) * nuf[i];
        nn[ii] = (n[i] + damp) + g[i];
    }
    REAL ed[5];
    ed[0] = ((cpsi * cth) * u + (-spsi) * v) + (cpsi * sth) * w;
    ed[1] = ((spsi * cth) * u + cpsi * v) + (sth * spsi) * w;
    ed[2] = (-sth) * u + cth * w;
    ed[3] = q;
    ed[4] = r / cth;
    double s1nd[5]; /* S1 nu_d': the same for every run */
    REAL s2ed[5], sw[5];
    UNROLL
    for (int i = 0; i < 5; i++) {
        double acc = C->S1[i][0] * nu_dot_d[0];
        REAL acc2 = C->S2[i][0] * (ed[0] - eta_dot_d[0]);
        REAL acc3 = C->S1[i][0] * (x[0] - nu_d[0]), acc4 = C->S2[i][0] * (x[5] - eta_d[0]);
        UNROLL
        for (int j = 1; j < 5; j++) {
            acc = acc + C->S1[i][j] * nu_dot_d[j];
            acc2 = acc2 + C->S2[i][j] * (ed[j] - eta_dot_d[j]);
            acc3 = acc3 + C->S1[i][j] * (x[j] - nu_d[j]);
            acc4 = acc4 + C->S2[i][j] * (x[5 + j] - eta_d[j]);
        }
        s1nd[i] = acc;
        s2ed[i] = acc2;
        const REAL sigma = acc3 + acc4;
        sw[i] = C->lam[i] * TANH(C->half_gamma * sigma);
    }
    UNROLL
    for (int i = 0; i < 5; i++) {
        double as1 = C->A[i][0] * s1nd[0];
        REAL kn = C->K[i][0] * nn[0], as2 = C->A[i][0] * s2ed[0], asw = C->A[i][0] * sw[0];
        UNROLL
        for (int j = 1; j < 5; j++) {
            kn = kn + C->K[i][j] * nn[j];
            as1 = as1 + C->A[i][j] * s1nd[j];
            as2 = as2 + C->A[i][j] * s2ed[j];
            asw = asw + C->A[i][j] * sw[j];
        }
        f[i] = ((kn + as1) + (-as2)) + (-asw);
    }
}

/* One held-control RK4 step from x at step k (t = k h); returns f'f h, writes the next state. */
static inline __attribute__((always_inline)) REAL FN(step)(const Veh *V, const FN(Unc) *U, const Ctrl *C, long k,
                                                          const REAL *x, const double *rp, REAL *xn)
{
    const double h = C->h, t = (double)k * h, hh = 0.5 * h;
    REAL f[5], k1[10], k2[10], k3[10], k4[10], y[10];
    FN(smc)(V, C, x, rp, f);
    FN(plant)(V, U, t, x, f, k1);
    UNROLL
    for (int i = 0; i < 10; i++) y[i] = x[i] + hh * k1[i];
    FN(plant)(V, U, t + hh, y, f, k2);
    UNROLL
    for (int i = 0; i < 10; i++) y[i] = x[i] + hh * k2[i];
    FN(plant)(V, U, t + hh, y, f, k3);
    UNROLL
    for (int i = 0; i < 10; i++) y[i] = x[i] + h * k3[i];
    FN(plant)(V, U, t + h, y, f, k4);
    const double h6 = h / 6.0;
    UNROLL
    for (int i = 0; i < 10; i++) xn[i] = x[i] + h6 * (((k1[i] + 2.0 * k2[i]) + 2.0 * k3[i]) + k4[i]);
    return ((((f[0] * f[0] + f[1] * f[1]) + f[2] * f[2]) + f[3] * f[3]) + f[4] * f[4]) * h;
}
