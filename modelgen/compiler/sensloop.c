/* The forward sensitivities of the fixed-step etd tick loop (csisynth.runtime.exponential_sensitivity),
 * compiled into every generated library beside tickloop.c.
 *
 * A fixed source: nothing of a model is pasted into it. It calls the library's ode and its forward
 * derivative by their fixed names, with CasADi's calling convention:
 *   ode(t, x, z[0], pa = [p; zd; u], u[0]) -> xdot
 *   fwd1_ode(t, x, z, pa, u, (4 nominal outputs), fwd_t, fwd_x, fwd_z, fwd_pa, fwd_u) -> fwd_xdot
 *
 * One call takes the steps of one tick (`substeps` output samples of `steps` steps each, the plan
 * of its kinks, the held zd and its derivatives dzd/dp after the tick's update, which the caller
 * makes) on the columns X = [x | dx/dp_1 | .. | dx/dp_q] at once: the steps of etd_loop in
 * tickloop.c without error control, each product of a step matrix M with a column vector taken on
 * the columns as M V_0 and M V_c + dM_c V_0 (dM_c the matrix's derivative along parameter c), and
 * f on the columns as [f | f_x X_c + f_pa dpa_c] (one fwd1_ode call per parameter). The stepper
 * pulses' integral adds dg/dp_c (the joint pulse table) and the start times' derivatives (moving the
 * edges inside the step, g' = e^(sigma A) B0); the kinematic drivers' cycloids add the
 * derivatives of their integrals and amplitudes. The module doc of
 * csisynth.runtime.exponential_sensitivity states the scheme; this file is its loop in C.
 *
 * Every array is column-major per column: a set of columns is (1 + q) vectors of n_x, a stacked
 * matrix (1 + q) n_x x n_x matrices [M, dM_1 .. dM_q].
 */
#include <float.h>
#include <math.h>
#include <stdlib.h>
#include <string.h>

typedef long long int casadi_int; /* CasADi's default, as in the generated sources */

int ode(const double **, double **, casadi_int *, double *, int);
int ode_work(casadi_int *, casadi_int *, casadi_int *, casadi_int *);
/* weak: a library without the ode's forward derivative (one of bare functions, as some tests make) still
 * loads, without the sensitivity loop (version 0) */
int fwd1_ode(const double **, double **, casadi_int *, double *, int) __attribute__((weak));
int fwd1_ode_work(casadi_int *, casadi_int *, casadi_int *, casadi_int *) __attribute__((weak));

/* the version of this interface (csisynth_etd_sensitivity_tick), 0 without fwd1_ode, 2 with several kinks in a
 * step's plan entry; the Python side takes only its own */
int csisynth_etd_sensitivity_version(void) { return fwd1_ode && fwd1_ode_work ? 2 : 0; }

/* What stays fixed over a run (set by the caller once, the runs of the drivers once per chunk). */
typedef struct {
    int n, q, np, nz, nu, substeps, steps, Q;
    double h;
    const double *full;      /* P1, R, P2, P3 of the step h: 4 stacked matrices */
    const double *fractions; /* (Q + 1) x 3 stacked matrices: P1, R, P2 of the steps j h / Q */
    const double *p, *u;     /* the parameters and inputs */
    const double *dp;        /* q x n_p: the parameters' seeds */
    /* stepper pulses: S steppers of pulse length d, responses B (S x (1 + q) columns), the joint pulse table
     * (S x (Qp + 1) x (m + 1) sets of columns: F1(i hq) B, then E(i hq) A^k B, k < m, and their derivatives) */
    int S, Qp, m;
    double hq;
    const double *d, *B, *table;
    /* kinematic drivers: D of them, omega and the responses V (D x (1 + q) columns), the cycloid integrals
     * forcing ((Q + 1) x D x 2 sets of columns: S, C of the step lengths j h / Q); the pulses of this chunk:
     * n_runs of them, each (driver, start, end, amplitude, q amplitude derivatives) */
    int D, n_runs;
    const double *omega, *V, *forcing;
    const int *run_driver;
    const double *run_start, *run_end, *run_amp, *run_damp;
} sens_model;

/* The live stepper pulses of the tick (held in zd): start, direction, stepper, slot in zd. */
typedef struct {
    int n;
    const double *start, *dir;
    const int *owner, *slot;
} live_pulses;

typedef struct {
    const sens_model *M;
    const live_pulses *L;
    const double *Szt;      /* q x n_zd, dzd/dp */
    double *pa, *seeds;     /* [p; zd; u] and per parameter its seed [dp_c; dzd/dp_c; 0] */
    double *dcoef;          /* 2 q scratch: a pulse's start derivatives and their coefficients */
    const double **arg;
    double **res;
    casadi_int *iw;
    double *w;
    size_t cols;            /* (1 + q) n */
} sens_work;

static double edge_width(double t, double h) {
    const double scale = fabs(t) > h ? fabs(t) : h;
    return 64.0 * DBL_EPSILON * scale;
}

static int edge_at(const sens_work *W, double t, double width) {
    const live_pulses *L = W->L;
    for (int j = 0; j < L->n; ++j) {
        const double a = L->start[j], b = a + W->M->d[L->owner[j]];
        if (fabs(a - t) <= width || fabs(b - t) <= width) return 1;
    }
    return 0;
}

/* on x86-64 an AVX2 variant of the products is chosen at load time where the processor has it (as in
 * tickloop.c) */
#if defined(__x86_64__) && defined(__GNUC__) && !defined(__clang__)
#define VECTOR_CLONES __attribute__((target_clones("avx2", "default")))
#else
#define VECTOR_CLONES
#endif

/* Y += M V on the columns: Y_0 += M V_0, Y_c += M V_c + dM_c V_0 (M a stacked matrix) */
VECTOR_CLONES static void cols_add(int n, int q, const double *restrict M, const double *restrict V, double *restrict Y) {
    const size_t nn = (size_t)n * n;
    for (int j = 0; j < n; ++j) {
        const double *restrict a = M + (size_t)j * n;
        for (int c = 0; c <= q; ++c) {
            const double v = V[(size_t)c * n + j];
            double *restrict y = Y + (size_t)c * n;
            for (int i = 0; i < n; ++i) y[i] += a[i] * v;
        }
    }
    for (int c = 1; c <= q; ++c) {
        const double *restrict dM = M + c * nn;
        double *restrict y = Y + (size_t)c * n;
        for (int j = 0; j < n; ++j) {
            const double *restrict a = dM + (size_t)j * n, v = V[j];
            for (int i = 0; i < n; ++i) y[i] += a[i] * v;
        }
    }
}

/* F = [f | df/dp_c] at (t, X), the stepper pulses' rates and the drivers' cycloids taken out */
static int f_cols(sens_work *W, double t, const double *X, double *F) {
    const sens_model *M = W->M;
    const int n = M->n, q = M->q, npa = M->np + M->nz + M->nu;
    for (int i = 0; i < 5; ++i) W->arg[i] = NULL;
    W->arg[0] = &t, W->arg[1] = X, W->arg[3] = W->pa;
    for (int i = 0; i < 4; ++i) W->res[i] = NULL;
    W->res[0] = F;
    if (ode(W->arg, W->res, W->iw, W->w, 0)) return 1;
    for (int c = 1; c <= q; ++c) {
        for (int i = 0; i < 14; ++i) W->arg[i] = NULL;
        W->arg[0] = &t, W->arg[1] = X, W->arg[3] = W->pa;
        W->arg[10] = X + (size_t)c * n, W->arg[12] = W->seeds + (size_t)(c - 1) * npa;
        for (int i = 0; i < 4; ++i) W->res[i] = NULL;
        W->res[0] = F + (size_t)c * n;
        if (fwd1_ode(W->arg, W->res, W->iw, W->w, 0)) return 1;
    }
    const live_pulses *L = W->L;
    for (int s = 0; s < M->S; ++s) {
        double r = 0.0;
        for (int j = 0; j < L->n; ++j)
            if (L->owner[j] == s && t >= L->start[j] && t < L->start[j] + M->d[s]) r += L->dir[j];
        if (r != 0.0) {
            const double *B = M->B + (size_t)s * W->cols;
            for (size_t e = 0; e < W->cols; ++e) F[e] -= r * B[e];
        }
    }
    for (int j = 0; j < M->n_runs; ++j) { /* amp sin(omega (t - start)) v and its derivatives */
        if (t < M->run_start[j] || t >= M->run_end[j]) continue;
        const int k = M->run_driver[j];
        const double sine = sin(M->omega[k] * (t - M->run_start[j])), amp = M->run_amp[j];
        const double *V = M->V + (size_t)k * W->cols;
        for (int e = 0; e < n; ++e) F[e] -= amp * sine * V[e];
        for (int c = 1; c <= q; ++c) {
            const double damp = M->run_damp[(size_t)j * q + c - 1];
            for (int e = 0; e < n; ++e) F[(size_t)c * n + e] -= sine * (amp * V[(size_t)c * n + e] + V[e] * damp);
        }
    }
    return 0;
}

/* I += the Taylor weights of delta from the pulse table's entry (s, i): rate 0: c g(sigma) on every
 * column; rate 1: the derivative columns c_1..c_q times g'(sigma) of the value's table */
VECTOR_CLONES static void pulse_series(const sens_model *M, size_t cols, int s, double sigma, double coef, const double *dcoef,
                         double *I) {
    const int n = M->n, q = M->q;
    int i = (int)(sigma / M->hq);
    if (i > M->Qp) i = M->Qp;
    if (i < 0) i = 0;
    const double delta = sigma - i * M->hq;
    const double *v = M->table + ((size_t)s * (M->Qp + 1) + i) * (M->m + 1) * cols;
    if (!dcoef) { /* c delta^k / k! of the terms k = 0 .. m on every column */
        double w = coef;
        for (int k = 0; k <= M->m; ++k) {
            if (k) w *= delta / k;
            if (w != 0.0)
                for (size_t e = 0; e < cols; ++e) I[e] += w * v[(size_t)k * cols + e];
        }
        return;
    }
    double w = 1.0; /* g' = sum_k delta^k / k! E(i hq) A^k B: the terms 1 .. m of the value column */
    for (int k = 0; k < M->m; ++k) {
        if (k) w *= delta / k;
        const double *restrict g = v + (size_t)(k + 1) * cols;
        for (int c = 1; c <= q; ++c) {
            const double wc = w * dcoef[c - 1];
            if (wc != 0.0)
                for (int e = 0; e < n; ++e) I[(size_t)c * n + e] += wc * g[e];
        }
    }
}

/* I = the pulses' integral over [t, t + h] on the columns, h = jq / Q of the step (pulse_integral of
 * tickloop.c): 1 if a stepper pulse's edge lies in [t, t + h), 2 if a pulse or a cycloid runs but no edge,
 * 0 if none runs (I zero) */
static int pulse_cols(sens_work *W, double t, double h, int jq, double *I) {
    const sens_model *M = W->M;
    const live_pulses *L = W->L;
    const int n = M->n, q = M->q;
    const double t1 = t + h;
    double *dcoef = W->dcoef;
    int found = 0, inside = 0;
    memset(I, 0, W->cols * sizeof(double));
    for (int j = 0; j < L->n; ++j) {
        const double a = L->start[j], b = a + M->d[L->owner[j]], dir = L->dir[j];
        if ((a >= t && a < t1) || (b >= t && b < t1)) found = 1;
        if (b <= t || a >= t1) continue;
        inside = 1;
        const int s = L->owner[j];
        pulse_series(M, W->cols, s, t1 - (a > t ? a : t), dir, NULL, I);
        if (b < t1) pulse_series(M, W->cols, s, t1 - b, -dir, NULL, I);
        /* the edges inside the step move with the start's derivative (the pulse length is fixed) */
        for (int c = 0; c < q; ++c) dcoef[c] = W->Szt[(size_t)c * M->nz + L->slot[j]];
        if (a > t) {
            for (int c = 0; c < q; ++c) dcoef[q + c] = -dir * dcoef[c];
            pulse_series(M, W->cols, s, t1 - a, 0.0, dcoef + q, I);
        }
        if (b < t1) {
            for (int c = 0; c < q; ++c) dcoef[q + c] = dir * dcoef[c];
            pulse_series(M, W->cols, s, t1 - b, 0.0, dcoef + q, I);
        }
    }
    if (inside && !found) found = 2;
    const double mid = t + 0.5 * h;
    for (int j = 0; j < M->n_runs; ++j) { /* amp (cos phi S + sin phi C), phi the phase at t */
        if (mid < M->run_start[j] || mid >= M->run_end[j]) continue;
        const int k = M->run_driver[j];
        const double phi = M->omega[k] * (t - M->run_start[j]), cos_phi = cos(phi), sin_phi = sin(phi);
        const double amp = M->run_amp[j], cs = amp * cos_phi, sn = amp * sin_phi;
        const double *restrict Sk = M->forcing + ((size_t)jq * M->D + k) * 2 * W->cols, *restrict Ck = Sk + W->cols;
        for (int e = 0; e < n; ++e) I[e] += cs * Sk[e] + sn * Ck[e];
        for (int c = 1; c <= q; ++c) {
            const double damp = M->run_damp[(size_t)j * q + c - 1];
            for (int e = 0; e < n; ++e) {
                const size_t ce = (size_t)c * n + e;
                I[ce] += cs * Sk[ce] + sn * Ck[ce] + (cos_phi * Sk[e] + sin_phi * Ck[e]) * damp;
            }
        }
        if (!found) found = 2;
    }
    return found;
}

/* ETD2RK on the columns from t with F0 (rk_step of tickloop.c): P = (P1, R, P2) of the step h, I the pulses'
 * integral (NULL: none); a and F1 scratch */
static int rk_cols(sens_work *W, const double *P, double t, double h, double *X, const double *F0, double *a,
                   double *F1, const double *I) {
    const sens_model *M = W->M;
    const int n = M->n, q = M->q;
    const size_t cols = W->cols, stacked = (size_t)(1 + q) * n * n;
    double t1 = t + h;
    if (edge_at(W, t1, edge_width(t1, h))) t1 -= 2 * edge_width(t1, h);
    memcpy(a, X, cols * sizeof(double));
    cols_add(n, q, P, F0, a);
    if (I)
        for (size_t e = 0; e < cols; ++e) a[e] += I[e];
    if (f_cols(W, t1, a, F1)) return 1;
    cols_add(n, q, P + stacked, F0, X);
    cols_add(n, q, P + 2 * stacked, F1, X);
    if (I) { /* + 2 I - P1 I / h */
        memset(a, 0, cols * sizeof(double));
        cols_add(n, q, P, I, a);
        for (size_t e = 0; e < cols; ++e) X[e] += 2.0 * I[e] - a[e] / h;
    }
    return 0;
}

static void *workspace(sens_work *W) {
    casadi_int sizes[2][4];
    if (ode_work(&sizes[0][0], &sizes[0][1], &sizes[0][2], &sizes[0][3])) return NULL;
    if (fwd1_ode_work(&sizes[1][0], &sizes[1][1], &sizes[1][2], &sizes[1][3])) return NULL;
    casadi_int most[4] = {14, 4, 1, 1};
    for (int f = 0; f < 2; ++f)
        for (int k = 0; k < 4; ++k) most[k] = sizes[f][k] > most[k] ? sizes[f][k] : most[k];
    W->arg = calloc(most[0], sizeof(double *));
    W->res = calloc(most[1], sizeof(double *));
    W->iw = malloc(most[2] * sizeof(casadi_int));
    W->w = malloc(most[3] * sizeof(double));
    return W->arg && W->res && W->iw && W->w ? W : NULL;
}

/* One tick from t_k on the columns: its update made by the caller (zd and Szt the held values after it),
 * `plan` its substeps x steps entries (-1 smooth, 0 a kink at a step's start, > 0 kinks inside it at j_1 < j_2 < ..
 * Q-ths of it, packed as j_1 + j_2 Q + ..: csisynth.runtime.exponential.kink_plan), X the
 * columns (left at the tick's end), history = 4 sets of columns X1, X2, F1, F2, *level the steps in it on
 * the same smooth piece (0 .. 3; the caller sets 0 where the update changed a held input); x_log gets the
 * columns at each output sample's start (substeps sets). Returns 0, -1 out of memory, 1 a failure of the
 * ode or its derivative. */
int csisynth_etd_sensitivity_tick(const sens_model *M, const live_pulses *L, double tk, const int *plan, double *X,
                                  const double *zd, const double *Szt, double *history, int *level, double *x_log) {
    const int n = M->n, q = M->q, Q = M->Q, npa = M->np + M->nz + M->nu;
    const size_t cols = (size_t)(1 + q) * n, stacked = cols * n;
    const double h = M->h;
    sens_work W = {M, L, Szt, NULL, NULL, NULL, NULL, NULL, NULL, NULL, cols};
    /* [p; zd; u] and q seeds, 2 q coefficients, then F0, a, F1, I, X_start, V1, V2, V3 */
    double *buf = malloc(((size_t)npa * (1 + q) + 2 * q + 8 * cols) * sizeof(double));
    int status = (!buf || !workspace(&W)) ? -1 : 0;
    if (status) goto done;
    W.pa = buf, W.seeds = buf + npa;
    memcpy(W.pa, M->p, M->np * sizeof(double));
    memcpy(W.pa + M->np, zd, M->nz * sizeof(double));
    memcpy(W.pa + M->np + M->nz, M->u, M->nu * sizeof(double));
    for (int c = 0; c < q; ++c) {
        double *s = W.seeds + (size_t)c * npa;
        memcpy(s, M->dp + (size_t)c * M->np, M->np * sizeof(double));
        memcpy(s + M->np, Szt + (size_t)c * M->nz, M->nz * sizeof(double));
        memset(s + M->np + M->nz, 0, M->nu * sizeof(double));
    }
    W.dcoef = W.seeds + (size_t)q * npa;
    double *F0 = W.dcoef + 2 * q, *a = F0 + cols, *F1 = a + cols, *I = F1 + cols, *X_start = I + cols;
    double *V1 = X_start + cols, *V2 = V1 + cols, *V3 = V2 + cols;
    double *X1 = history, *X2 = X1 + cols, *H1 = X2 + cols, *H2 = H1 + cols; /* H1, H2: F1, F2 of the history */
    const double *P1 = M->full, *P2 = M->full + 2 * stacked, *P3 = M->full + 3 * stacked;
    for (int sub = 0; sub < M->substeps && !status; ++sub) {
        memcpy(x_log + (size_t)sub * cols, X, cols * sizeof(double));
        for (int j = 0; j < M->steps; ++j) {
            const int split = plan[sub * M->steps + j];
            double t = tk + (sub * M->steps + j) * h;
            double t_f = edge_at(&W, t, edge_width(t, h)) ? t + 2 * edge_width(t, h) : t;
            if ((status = f_cols(&W, t_f, X, F0))) break; /* on the step's side of a pulse edge at t */
            if (split > 0) { /* kinks inside: ETD2RK steps from kink to kink (as tickloop.c), the history restarts */
                const double t_step = t;
                for (int from = 0, code = split; from < Q && !status; code /= Q) {
                    const int to = code ? code % Q : Q;
                    const double hp = (to == Q ? h : h * to / Q) - h * from / Q;
                    if (from > 0) {
                        t_f = edge_at(&W, t, edge_width(t, h)) ? t + 2 * edge_width(t, h) : t;
                        if ((status = f_cols(&W, t_f, X, F0))) break;
                    }
                    const int run = pulse_cols(&W, t, hp, to - from, I);
                    if ((status = rk_cols(&W, M->fractions + (size_t)(to - from) * 3 * stacked, t, hp, X, F0, a, F1,
                                          run ? I : NULL)))
                        break;
                    from = to;
                    t = t_step + h * from / Q;
                }
                if (status) break;
                *level = 0;
                continue;
            }
            const int running = pulse_cols(&W, t, h, Q, I);
            if (running == 1) { /* a pulse edge in the step: ETD2RK across it, the history restarts */
                if ((status = rk_cols(&W, M->full, t, h, X, F0, a, F1, I))) break;
                *level = 0;
                continue;
            }
            if (split == 0) *level = 0;
            memcpy(X_start, X, cols * sizeof(double));
            if (*level >= 2) { /* ETD3 */
                for (size_t e = 0; e < cols; ++e) {
                    const double d = X[e] - X1[e], D = d - (X1[e] - X2[e]);
                    const double df = F0[e] - H1[e], D2f = df - (H1[e] - H2[e]);
                    X[e] += d + D;
                    V1[e] = F0[e] - (d + 0.5 * D) / h;
                    V2[e] = df + 0.5 * D2f - D / h;
                    V3[e] = D2f;
                }
                cols_add(n, q, P1, V1, X);
                cols_add(n, q, P2, V2, X);
                cols_add(n, q, P3, V3, X);
            } else if (*level == 1) { /* ETD2 */
                for (size_t e = 0; e < cols; ++e) {
                    const double d = X[e] - X1[e];
                    X[e] += d;
                    V1[e] = F0[e] - d / h;
                    V2[e] = F0[e] - H1[e];
                }
                cols_add(n, q, P1, V1, X);
                cols_add(n, q, P2, V2, X);
            } else if ((status = rk_cols(&W, M->full, t, h, X, F0, a, F1, running ? I : NULL))) {
                break;
            }
            if (running && *level > 0) /* the multistep steps add the pulses */
                for (size_t e = 0; e < cols; ++e) X[e] += I[e];
            memcpy(X2, X1, cols * sizeof(double)); /* the history: X1, F1 <- X_start, F0 */
            memcpy(X1, X_start, cols * sizeof(double));
            memcpy(H2, H1, cols * sizeof(double));
            memcpy(H1, F0, cols * sizeof(double));
            *level = *level < 3 ? *level + 1 : 3;
        }
    }
done:
    free(W.arg);
    free(W.res);
    free(W.iw);
    free(W.w);
    free(buf);
    return status;
}
