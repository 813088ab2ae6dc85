/* The etd tick loop (csisynth.runtime.exponential), compiled into every generated library.
 *
 * A fixed source: nothing of a model is pasted into it. It calls the library's generated
 * functions by their fixed names, with CasADi's calling convention:
 *   ode(t, x, z[0], pa = [p; zd; u], u[0]) -> xdot
 *   update(t, tick, x, zd, u, p) -> zd_next
 *   outputs(t, x, zd, u, p) -> (y, xdot)
 * and reads the vector sizes from their sparsity patterns (csisynth_sizes).
 *
 * One tick k (t_k = k base_tick): the discrete blocks update, then `substeps` output samples,
 * each the outputs at the start of the substep (with xdot there, the first step's f0)
 * followed by `steps` steps of h = base_tick / (substeps steps). A step from x with f0 = f(t, x)
 * is one of, with the history x1, f1 and x2, f2 of the last two steps,
 *   ETD3 (multistep):  d = x - x1,  D = d - (x1 - x2),  df = f0 - f1,  D2f = df - (f1 - f2),
 *                      x <- x + d + D + P1 (f0 - (d + D / 2) / h) + P2 (df + D2f / 2 - D / h) + P3 D2f
 *   ETD2 (multistep):  x <- x + d + P1 (f0 - d / h) + P2 df
 *   ETD2RK:            a = x + P1 f0;  x <- x + R f0 + P2 f(t + h, a)
 * each as far as the history is on the same smooth piece of the forcing: ETD2RK for the first
 * step of a run, the step after an update changed a held input that the ode reads, and the
 * steps at a break in the forcing's rate (plan[step] = 0: at its start; plan[step] > 0: at
 * j_1 < j_2 < .. of Q-ths of the step, packed as j_1 + j_2 Q + j_3 Q^2 + .., which is then split
 * into ETD2RK steps of j_1 h / Q, (j_2 - j_1) h / Q, .., (Q - j_last) h / Q, and the next step is
 * ETD2RK again); ETD2 for the step after a whole ETD2RK step. The
 * history passes from chunk to chunk, so the steps do not depend on the chunks. The matrices
 * (n_x x n_x, column-major) come from csisynth.runtime.exponential.PhiTable; those of the split steps from
 * fractions[j] (P1, R, P2 of j h / Q).
 *
 * Stepper blocks (csisynth.runtime.exponential.PulseTable): the rate r_s(t) of stepper s is a sum of
 * rectangular pulses, dir_j over [start_j, start_j + d_s), whose slots the update holds in zd. The
 * ode is affine in it: f = f_smooth + B_s r_s(t) with B_s the response to a unit pulse at the run's
 * start. The steps take the smooth part f - B_s r_s(t) (at every evaluation, with the block's own
 * comparisons of t against the slots) and add the pulses' integral in closed form,
 *   I = sum_j dir_j (g_s(t + h - a_j) - g_s(t + h - b_j)),  g_s(sigma) = sigma phi_1(sigma A) B_s,
 * [a_j, b_j] the part of pulse j inside the step: exact for the linear dynamics whatever the edges.
 * g_s comes from its table at sigma = i h / Qp plus a Taylor series in the rest (pulse_table). A
 * step with an edge in [t, t + h) is an ETD2RK step and restarts the history (the response to the
 * pulses drifts from B_s with the state: that small part jumps at the edges). Under error control the
 * history cannot be carried across instead: with the jump of N = f - A x there and the break of its
 * slope, (f_x - A) times the jump of f, added to the history's f (tried, measured), sad-steady at reltol
 * 1e-8 still failed the estimate at the SAD drive's edges from its third tick on, where the restarts pass
 * (likely the break of the higher derivatives, through the stiff drive's response, which that leaves).
 *
 * Kinematic drivers (csisynth.runtime.exponential.cycloid_integrals): a cycloid pulse j of driver k forces
 * the ode by amp_j sin(omega_k (t - start_j)) v_k; the steps take f less that and add its integral over the
 * step, amp_j (cos phi S_k + sin phi C_k), phi the phase at the step's start, S_k and C_k from `forcing` for
 * the step's length (j h / q); a pulse counts as running over a whole step if it runs at the step's middle
 * (the caller splits the steps at its start and end, and restarts nothing where they fall on a step's start).
 *
 * Error control (csisynth_etd_controlled): at each ETD3 step with a third step x3, f3 in the history,
 * its local error is estimated by the next term of the exponential Adams method (ETD4 - ETD3),
 * G3 (N_n - 3 N_n-1 + 3 N_n-2 - N_n-3), G3 = P4 + P3 + P2 / 3 (P4 = h phi_4(h A)), N = f - A x:
 *   est = G3 D3f - (G3 A) D3x      (D3f = f0 - 3 f1 + 3 f2 - f3, D3x the same of x, x1, x2, x3)
 * and measured as CVODES does, in the weighted RMS norm with weights 1 / (reltol |x_i| + abstol) at the
 * step's start. A restart of a smooth piece is two ETD2RK steps of n_r substeps each (rk_substeps), whose
 * error the first ETD3 step after them estimates, RESTART_SHARE G2 D2N / n_r^2 with G2 = P3 + P2 / 2 (ETD3 - ETD2
 * there); where it exceeds 1 the tick is taken again with 2 n_r (stop[1] = 1: the caller changes nothing), and
 * n_r halves from the next tick on where it stays well below (never within a tick: two restarts in one tick would
 * otherwise trade n_r back and forth, the tick taken again for ever; so a tick is taken again at most four times). A
 * step across a stepper pulse's edge is one ETD2RK step, as with fixed steps (the restart after it is estimated). At an update that changes a held input, the history is kept and its f
 * take the jump f(t_k, x, zd_new) - f(t_k, x, zd_old) (the restart otherwise). The history holds HISTORY steps,
 * so that a longer step keeps it (history_convert). If an estimate exceeds 1 in tick i, the loop stops with
 * x, zd and the history as they were at the start of tick i (before its update), so that the caller can
 * re-linearise or shorten the step and go on from there; err_log[i] holds each tick's largest estimate. The
 * steps split at a kink or taken across a pulse edge (ETD2RK) carry no estimate.
 */
#include <float.h>
#include <math.h>
#include <stdlib.h>
#include <string.h>

typedef long long int casadi_int;  /* CasADi's default, as in the generated sources */
typedef int (*casadi_fn)(const double **arg, double **res, casadi_int *iw, double *w, int mem);
typedef int (*work_fn)(casadi_int *sz_arg, casadi_int *sz_res, casadi_int *sz_iw, casadi_int *sz_w);

int ode(const double **, double **, casadi_int *, double *, int);
int update(const double **, double **, casadi_int *, double *, int);
int outputs(const double **, double **, casadi_int *, double *, int);
int ode_work(casadi_int *, casadi_int *, casadi_int *, casadi_int *);
int update_work(casadi_int *, casadi_int *, casadi_int *, casadi_int *);
int outputs_work(casadi_int *, casadi_int *, casadi_int *, casadi_int *);
const casadi_int *ode_sparsity_in(casadi_int);
const casadi_int *update_sparsity_in(casadi_int);
const casadi_int *outputs_sparsity_out(casadi_int);
casadi_int outputs_n_out(void);

/* the version of the loop's interface (csisynth_etd_controlled): 2 with the stepper pulses, 3 with the error
 * control, 4 with the kinematic drivers' cycloids in closed form, 5 with the six-step history and restart
 * substeps, 6 with several kinks in a step's plan entry, 7 with the last restart's substeps in the history; the
 * Python side takes only its own */
int csisynth_etd_version(void) { return 7; }

/* n_x, n_zd, n_u, n_p, n_y and the number of outputs of `outputs` (2): the caller checks
 * them against the manifest's tables */
void csisynth_sizes(long *out) {
    out[0] = (long)ode_sparsity_in(1)[0];
    out[1] = (long)update_sparsity_in(3)[0];
    out[2] = (long)update_sparsity_in(4)[0];
    out[3] = (long)update_sparsity_in(5)[0];
    out[4] = (long)outputs_sparsity_out(0)[0];
    out[5] = (long)outputs_n_out();
}

/* y += A v (+ B w (+ C c)) for dense column-major n x n matrices: unit-stride columns, vectorised;
 * on x86-64 an AVX2 variant is chosen at load time where the processor has it. One pass for
 * the products of a step (measured 4.1 against 4.9 us for two of 110 x 110). */
#if defined(__x86_64__) && defined(__GNUC__) && !defined(__clang__)
#define VECTOR_CLONES __attribute__((target_clones("avx2", "default")))
#else
#define VECTOR_CLONES
#endif
VECTOR_CLONES static void add_matvec(int n, const double *restrict A, const double *restrict v, double *restrict y) {
    for (int j = 0; j < n; ++j) {
        const double vj = v[j], *restrict a = A + (size_t)j * n;
        for (int i = 0; i < n; ++i) y[i] += a[i] * vj;
    }
}

VECTOR_CLONES static void add_matvec2(int n, const double *restrict A, const double *restrict v,
                                      const double *restrict B, const double *restrict w, double *restrict y) {
    for (int j = 0; j < n; ++j) {
        const double vj = v[j], wj = w[j], *restrict a = A + (size_t)j * n, *restrict b = B + (size_t)j * n;
        for (int i = 0; i < n; ++i) y[i] += a[i] * vj + b[i] * wj;
    }
}

VECTOR_CLONES static void add_matvec3(int n, const double *restrict A, const double *restrict v,
                                      const double *restrict B, const double *restrict w, const double *restrict C,
                                      const double *restrict c, double *restrict y) {
    for (int j = 0; j < n; ++j) {
        const double vj = v[j], wj = w[j], cj = c[j];
        const double *restrict a = A + (size_t)j * n, *restrict b = B + (size_t)j * n, *restrict g = C + (size_t)j * n;
        for (int i = 0; i < n; ++i) y[i] += a[i] * vj + b[i] * wj + g[i] * cj;
    }
}

/* y += A v for a column-major rows x cols A, four columns a pass over y (the pulse table's Taylor
 * sums: 25 columns of 110, 0.27 against 0.52-0.63 us for 25 passes of one column, measured) */
VECTOR_CLONES static void add_columns(int rows, int cols, const double *restrict A, const double *restrict v,
                                      double *restrict y) {
    int j = 0;
    for (; j + 4 <= cols; j += 4) {
        const double v0 = v[j], v1 = v[j + 1], v2 = v[j + 2], v3 = v[j + 3];
        const double *restrict a = A + (size_t)j * rows, *restrict b = a + rows, *restrict c = b + rows,
                               *restrict d = c + rows;
        for (int i = 0; i < rows; ++i) y[i] += a[i] * v0 + b[i] * v1 + c[i] * v2 + d[i] * v3;
    }
    for (; j < cols; ++j) {
        const double vj = v[j], *restrict a = A + (size_t)j * rows;
        for (int i = 0; i < rows; ++i) y[i] += a[i] * vj;
    }
}

typedef struct {
    const double **arg;
    double **res;
    casadi_int *iw;
    double *w;
} workspace;

static int workspace_alloc(workspace *ws) {
    work_fn sizes[3] = {ode_work, update_work, outputs_work};
    casadi_int arg = 0, res = 0, iw = 0, w = 0;
    for (int i = 0; i < 3; ++i) {
        casadi_int a, r, n_iw, n_w;
        if (sizes[i](&a, &r, &n_iw, &n_w)) return 1;
        arg = a > arg ? a : arg;
        res = r > res ? r : res;
        iw = n_iw > iw ? n_iw : iw;
        w = n_w > w ? n_w : w;
    }
    ws->arg = calloc(arg > 6 ? arg : 6, sizeof(double *));
    ws->res = calloc(res > 4 ? res : 4, sizeof(double *));
    ws->iw = malloc((iw + 1) * sizeof(casadi_int));
    ws->w = malloc((w + 1) * sizeof(double));
    return !(ws->arg && ws->res && ws->iw && ws->w);
}

static void workspace_free(workspace *ws) {
    free(ws->arg);
    free(ws->res);
    free(ws->iw);
    free(ws->w);
}

/* f(arg) -> (out, out2): out2 NULL for a function of one output, or to skip the second */
static int call(casadi_fn f, workspace *ws, const double *const *arg, int n_arg, double *out, double *out2) {
    for (int i = 0; i < n_arg; ++i) ws->arg[i] = arg[i];
    ws->res[0] = out;
    ws->res[1] = out2;
    for (int i = 2; i < 4; ++i) ws->res[i] = NULL;
    return f(ws->arg, ws->res, ws->iw, ws->w, 0);
}

/* The stepper blocks' rate pulses (see the top). `ints` = (S, Qp, m, then per stepper the offset
 * of its slots in zd and its number of slots K); `d` the pulse lengths (s); `B` the responses
 * (S x n_x); `table` per stepper (Qp + 1) x (m + 1) vectors of n_x: for i = 0 .. Qp, F1(i hq) B,
 * then E(i hq) A^k B, k = 0 .. m - 1, where F1(a) = a phi_1(a A) and E(a) = e^(aA). */
typedef struct {
    int S, Qp, m;
    const int *ints;
    const double *d, *B, *table;
    double hq;
    /* the kinematic drivers' cycloid pulses (see the top): D drivers, n_runs pulses of this chunk, each
     * (driver, start, end, amplitude); omega and v per driver; forcing ((q + 1) x D x 2 x n_x) the integrals
     * (S, C) of the step lengths j h / q */
    int D, n_runs;
    const int *run_driver;
    const double *run_start, *run_end, *run_amp, *omega, *v, *forcing;
} pulses;

static int forced(const pulses *P) { return P->S || P->D; }

static const double NO_PULSE = 1e29; /* slots at or beyond this hold no pulse (STEPPER_IDLE_SLOT is 1e30) */

/* f -= sum_s B_s r_s(t), r_s as the stepper block's output evaluates it */
static void pulse_smooth(const pulses *P, int nx, const double *zd, double t, double *f) {
    for (int s = 0; s < P->S; ++s) {
        const int off = P->ints[3 + 2 * s], K = P->ints[4 + 2 * s];
        const double d = P->d[s];
        double r = 0.0;
        for (int j = 0; j < K; ++j)
            if (t >= zd[off + j] && t < zd[off + j] + d) r += zd[off + K + j];
        if (r != 0.0)
            for (int e = 0; e < nx; ++e) f[e] -= P->B[(size_t)s * nx + e] * r;
    }
    for (int j = 0; j < P->n_runs; ++j) { /* the drivers' cycloids: amp sin(omega (t - start)) v */
        if (t < P->run_start[j] || t >= P->run_end[j]) continue;
        const int k = P->run_driver[j];
        const double c = P->run_amp[j] * sin(P->omega[k] * (t - P->run_start[j])), *restrict v = P->v + (size_t)k * nx;
        for (int e = 0; e < nx; ++e) f[e] -= c * v[e];
    }
}

/* the width (s) within which a pulse edge counts as at t: back-to-back pulses placed by
 * the update touch to round-off, leaving gaps or overlaps of an ulp, where the rate read at
 * that instant is not the rate around it */
static double edge_width(double t, double h) {
    const double scale = fabs(t) > h ? fabs(t) : h;
    return 64.0 * DBL_EPSILON * scale;
}

/* whether a pulse edge lies within edge_width of t */
static int pulse_edge_at(const pulses *P, const double *zd, double t, double width) {
    for (int s = 0; s < P->S; ++s) {
        const int off = P->ints[3 + 2 * s], K = P->ints[4 + 2 * s];
        for (int j = 0; j < K; ++j) {
            const double a = zd[off + j];
            if (zd[off + K + j] == 0.0 || a >= NO_PULSE) continue;
            if (fabs(a - t) <= width || fabs(a + P->d[s] - t) <= width) return 1;
        }
    }
    return 0;
}

/* out += c g_s(sigma), 0 <= sigma <= the step */
static void pulse_add_g(const pulses *P, int nx, int s, double sigma, double c, double *restrict out) {
    int i = (int)(sigma / P->hq);
    if (i > P->Qp) i = P->Qp;
    if (i < 0) i = 0;
    const double delta = sigma - i * P->hq;
    const double *v = P->table + ((size_t)s * (P->Qp + 1) + i) * (P->m + 1) * nx;
    double w[64];
    w[0] = c;
    double term = c;
    for (int k = 0; k < P->m; ++k) {
        term *= delta / (k + 1);
        w[k + 1] = term; /* c delta^(k+1) / (k+1)! */
    }
    add_columns(nx, delta == 0.0 ? 1 : P->m + 1, v, w, out); /* at a table point: its value alone */
}

/* I = the pulses' integral over [t, t + h] (zero if none runs), h = jq h_full / q; returns 1 if a stepper pulse edge
 * lies in [t, t + h), 2 if a pulse runs (or a driver's cycloid, which the steps take as running over the whole
 * step if it runs at the step's middle: the kinks split the steps at its start and end) but no edge lies there,
 * 0 if none runs */
static int pulse_integral(const pulses *P, int nx, const double *zd, double t, double h, int jq, double *I) {
    int found = 0;
    const double t1 = t + h;
    memset(I, 0, nx * sizeof(double));
    for (int s = 0; s < P->S; ++s) {
        const int off = P->ints[3 + 2 * s], K = P->ints[4 + 2 * s];
        const double d = P->d[s];
        for (int j = 0; j < K; ++j) {
            const double a = zd[off + j], b = a + d, dir = zd[off + K + j];
            if (dir == 0.0 || a >= NO_PULSE) continue;
            if ((a >= t && a < t1) || (b >= t && b < t1)) found = 1;
            if (b <= t || a >= t1) continue;
            if (!found) found = 2;
            pulse_add_g(P, nx, s, t1 - (a > t ? a : t), dir, I);
            if (b < t1) pulse_add_g(P, nx, s, t1 - b, -dir, I);
        }
    }
    const double mid = t + 0.5 * h;
    for (int j = 0; j < P->n_runs; ++j) { /* amp (cos phi S + sin phi C), phi the phase at t */
        if (mid < P->run_start[j] || mid >= P->run_end[j]) continue;
        const int k = P->run_driver[j];
        const double phi = P->omega[k] * (t - P->run_start[j]), cs = P->run_amp[j] * cos(phi),
                     sn = P->run_amp[j] * sin(phi);
        const double *restrict Sk = P->forcing + ((size_t)jq * P->D + k) * 2 * nx, *restrict Ck = Sk + nx;
        for (int e = 0; e < nx; ++e) I[e] += cs * Sk[e] + sn * Ck[e];
        if (!found) found = 2;
    }
    return found;
}

/* ETD2RK step of x from t with f0 = f(t, x) (smooth part): matrices M = (P1, R, P2) of its length h; with the
 * pulses' integral I over the step (NULL: none), a = x + P1 f0 + I (overwritten) and
 * x <- x + R f0 + P2 f(t + h, a) + I - P2 A I, P2 A = P1 / h - 1 */
static int rk_step(const double *M, int nx, double t, double h, double *x, const double *f0, double *a, double *f1,
                   double *pa, workspace *ws, long *calls, const pulses *P, const double *zd, const double *I) {
    const size_t nn = (size_t)nx * nx;
    double t1 = t + h;
    if (P->S && pulse_edge_at(P, zd, t1, edge_width(t1, h))) t1 -= 2 * edge_width(t1, h); /* the step's side */
    const double *arg[5] = {&t1, a, NULL, pa, NULL};
    memcpy(a, x, nx * sizeof(double));
    add_matvec(nx, M, f0, a);
    if (I)
        for (int e = 0; e < nx; ++e) a[e] += I[e];
    ++calls[1];
    if (call(ode, ws, arg, 5, f1, NULL)) return 1;
    if (forced(P)) pulse_smooth(P, nx, zd, t1, f1);
    if (I) { /* the stage a is done with: it takes -I / h, for P2 A I = P1 I / h - I in the same pass */
        for (int e = 0; e < nx; ++e) {
            x[e] += 2.0 * I[e];
            a[e] = -I[e] / h;
        }
        add_matvec3(nx, M + nn, f0, M + 2 * nn, f1, M, a, x);
    } else {
        add_matvec2(nx, M + nn, f0, M + 2 * nn, f1, x);
    }
    return 0;
}

/* Under error control, an ETD2RK step of h from t as n_r ETD2RK substeps of h / n_r (matrices fractions[q / n_r], M
 * for n_r = 1): the steps of a restart of the history, n_r set by their error (etd_loop). f0: f at t (smooth part);
 * a, f1, fs, I: room for n_x each. Returns 1 if a generated function failed. */
static int rk_substeps(const double *M, const double *fractions, int q, int n_r, int nx, double t, double h, double *x,
                       const double *f0, double *a, double *f1, double *fs, double *pa, workspace *ws, long *calls,
                       const pulses *P, const double *zd, double *I) {
    const int jq = q / n_r;
    const double hs = h / n_r, *Ms = n_r == 1 ? M : fractions + (size_t)jq * 3 * nx * nx;
    for (int i = 0; i < n_r; ++i) {
        const double ts = t + i * hs;
        if (i > 0) { /* f on the substep's side of an edge at its start */
            double t_in = ts;
            if (P->S && pulse_edge_at(P, zd, ts, edge_width(ts, h))) t_in += 2 * edge_width(ts, h);
            const double *arg[5] = {&t_in, x, NULL, pa, NULL};
            ++calls[1];
            if (call(ode, ws, arg, 5, fs, NULL)) return 1;
            if (forced(P)) pulse_smooth(P, nx, zd, t_in, fs);
        }
        const int run = forced(P) ? pulse_integral(P, nx, zd, ts, hs, jq, I) : 0;
        if (rk_step(Ms, nx, ts, hs, x, i ? fs : f0, a, f1, pa, ws, calls, P, zd, run ? I : NULL)) return 1;
    }
    return 0;
}

/* the restarts' substeps under error control: at most MOST_RESTART_SUBSTEPS; their error, estimated after them as
 * RESTART_SHARE G2 D2N / n_r^2 (two ETD2RK steps of n_r substeps err by 2 h^3 N'' / (12 n_r^2) where N is smooth,
 * the ETD2 step that G2 D2N estimates by 5 h^3 N'' / 12), halves them where a quarter of it stays below
 * RESTART_FEWER */
enum { MOST_RESTART_SUBSTEPS = 16 };
static const double RESTART_SHARE = 0.4, RESTART_FEWER = 0.1;

enum { HISTORY = 6, FIXED_HISTORY = 3 }; /* the steps the history holds under error control, with fixed steps */
enum { HISTORY_HEADER = 4 };              /* the history's values before its steps (etd_loop) */

/* Under error control, the history of steps h_old made one of steps h = m h_old (a longer step): its every m-th
 * step. Returns the steps in the new history (0 for a shorter step: where the step had to be halved, N is not
 * resolved at h_old, so that no interpolation of the history's N can be trusted; the history restarts). */
static int history_convert(double h_old, double h, int level, double **hx, double **hf) {
    const double ratio = h / h_old;
    const int m = (int)lround(ratio);
    if (m < 1 || fabs(ratio - m) > 1e-9 * m) return 0;
    double *tx[HISTORY], *tf[HISTORY];
    int used[HISTORY] = {0}, n_new = level / m, k = 0;
    for (int j = 0; j < n_new; ++j) tx[j] = hx[(j + 1) * m - 1], tf[j] = hf[(j + 1) * m - 1], used[(j + 1) * m - 1] = 1;
    for (int j = 0; j < HISTORY; ++j)
        if (!used[j]) tx[n_new + k] = hx[j], tf[n_new + k] = hf[j], ++k;
    memcpy(hx, tx, sizeof tx);
    memcpy(hf, tf, sizeof tf);
    return n_new;
}

/* Runs ticks k0 .. k0 + n_ticks - 1 from (x, zd, history), which it leaves at the end of the
 * last tick (undefined after a failure); history = (steps in it, negative while a restart's error is not
 * estimated yet; the step h of its steps; the restarts' substeps n_r; the substeps of the last restart, whose
 * error may not be estimated yet; x1 .. x6; f1 .. f6): HISTORY_HEADER + 12 n_x values, zero
 * at a run's start (fixed steps use three of the six). `full` holds P1, R, P2, P3 of the step h; `held` flags the
 * entries of zd that the ode reads; `plan` has one entry per step (-1: smooth), `q` = Q;
 * `calls` counts the calls of outputs and ode (added to).
 * Writes, per tick, the held discrete state to zd_log (n_ticks x n_zd, row-major) and per
 * output sample the states and outputs at its start to x_log and y_log (n_ticks substeps
 * rows). Returns 0, -1 if out of memory, or 1 + the index of the tick in which a generated
 * function reported failure (logs complete up to the tick before). */
static int etd_loop(const double *full, const double *fractions, int q, const int *plan, const int *held,
                    double base_tick, int substeps, int steps, long k0, int n_ticks, double *x, double *zd,
                    double *history, const double *u, const double *p, double *x_log, double *y_log, double *zd_log,
                    long *calls, const int *pulse_ints, const double *pulse_d, const double *pulse_B,
                    const double *pulse_table, double pulse_hq, const double *tol, double *err_log, long *stop,
                    const int *driver_ints, const double *driver_omega, const double *driver_v,
                    const double *driver_forcing, const double *runs) {
    long n[6];
    csisynth_sizes(n);
    const int nx = (int)n[0], nz = (int)n[1], nu = (int)n[2], np = (int)n[3], ny = (int)n[4];
    const size_t nn = (size_t)nx * nx;
    const double h = base_tick / (substeps * steps);
    const double *P1 = full, *P2 = full + 2 * nn, *P3 = full + 3 * nn, *G3 = full + 4 * nn, *G3A = full + 5 * nn;
    const double *G2 = full + 6 * nn, *G2A = full + 7 * nn;
    const int control = tol && tol[0] > 0.0, depth = control ? HISTORY : FIXED_HISTORY;
    const double reltol = control ? tol[0] : 0.0, abstol = control ? tol[1] : 0.0;
    workspace ws = {0};
    const int D = driver_ints ? driver_ints[0] : 0, n_runs = driver_ints ? driver_ints[1] : 0;
    const pulses P = {pulse_ints[0], pulse_ints[1], pulse_ints[2], pulse_ints, pulse_d, pulse_B, pulse_table, pulse_hq,
                      D, n_runs, driver_ints ? driver_ints + 2 : NULL, runs, runs ? runs + n_runs : NULL,
                      runs ? runs + 2 * n_runs : NULL, driver_omega, driver_v, driver_forcing};
    const int n_pa = np + nz + nu, n_hist = 2 * HISTORY;
    /* f0, v1 .. v3, the history, x_start, I, est, fs and saved's x and history (9 + 2 n_hist columns); pa; znew and
     * saved's zd */
    double *buf = malloc((size_t)((9 + 2 * n_hist) * nx + n_pa + 2 * nz) * sizeof(double));
    int status = (workspace_alloc(&ws) || !buf) ? -1 : 0;
    double *f0 = buf, *v1 = f0 + nx, *v2 = v1 + nx, *v3 = v2 + nx, *hx[HISTORY], *hf[HISTORY];
    for (int k = 0; k < HISTORY; ++k) hx[k] = v3 + (1 + k) * nx, hf[k] = v3 + (1 + HISTORY + k) * nx;
    double *x_start = v3 + (1 + n_hist) * nx;
    double *I = x_start + nx, *pa = I + nx, *znew = pa + n_pa;
    double *est = znew + nz, *fs = est + nx, *saved = fs + nx; /* saved: x, the history, zd */
    if (stop) stop[0] = -1, stop[1] = 0;
    int level = 0; /* steps in the history on the same smooth piece as the next step (0 .. depth) */
    double h_hist = h; /* the step of the history's steps */
    int n_r = 1, restart_nr = 1; /* under control: the restarts' substeps, now and in the last restart */
    int restart_pending = 0; /* under control: a restart whose error the step at level 2 estimates */
    if (!status) {
        memcpy(pa, p, np * sizeof(double));
        memcpy(pa + np, zd, nz * sizeof(double));
        memcpy(pa + np + nz, u, nu * sizeof(double));
        level = (int)history[0];
        restart_pending = level < 0; /* a restart not estimated yet: its level stored negative */
        level = abs(level);
        h_hist = history[1];
        n_r = history[2] >= 1 ? (int)history[2] : 1;
        restart_nr = history[3] >= 1 ? (int)history[3] : n_r;
        for (int k = 0; k < HISTORY; ++k) {
            memcpy(hx[k], history + HISTORY_HEADER + k * nx, nx * sizeof(double));
            memcpy(hf[k], history + HISTORY_HEADER + (HISTORY + k) * nx, nx * sizeof(double));
        }
        if (level > 0 && !control && fabs(h_hist - h) > 1e-9 * h) level = 0; /* steps of another length */
    }
    for (int i = 0; i < n_ticks && !status; ++i) {
        const double tick = (double)(k0 + i), tk = tick * base_tick;
        const double *up_arg[6] = {&tk, &tick, x, zd, u, p};
        const int level_saved = level;
        int restart_here = 0, pending_saved = restart_pending; /* a restart began in this tick (so that taking the tick again takes it again) */
        const double h_hist_saved = h_hist;
        const int restart_nr_saved = restart_nr; /* a restart's substeps, pending from an earlier tick */
        if (control) {
            memcpy(saved, x, nx * sizeof(double));
            for (int k = 0; k < HISTORY; ++k) {
                memcpy(saved + (1 + k) * nx, hx[k], nx * sizeof(double));
                memcpy(saved + (1 + HISTORY + k) * nx, hf[k], nx * sizeof(double));
            }
            memcpy(saved + (1 + n_hist) * nx, zd, nz * sizeof(double));
            err_log[i] = 0.0;
        }
        int rejected = 0, local_retry = 0;
        int more = 0, fewer = 0; /* under control: a restart in this tick asked for more substeps, or allowed fewer */
        if (call(update, &ws, up_arg, 6, znew, NULL)) { status = 1 + i; break; }
        int changed = 0;
        for (int e = 0; e < nz; ++e)
            if (held[e] && znew[e] != zd[e]) changed = 1;
        if (changed && control && level > 0) { /* the jump of the rest at t_k, added to the history's f */
            const double *arg[5] = {&tk, x, NULL, pa, NULL};
            calls[1] += 2;
            if (call(ode, &ws, arg, 5, v1, NULL)) { status = 1 + i; break; }
            if (forced(&P)) pulse_smooth(&P, nx, zd, tk, v1);
            memcpy(pa + np, znew, nz * sizeof(double));
            if (call(ode, &ws, arg, 5, v2, NULL)) { status = 1 + i; break; }
            if (forced(&P)) pulse_smooth(&P, nx, znew, tk, v2);
            for (int k = 0; k < level; ++k)
                for (int e = 0; e < nx; ++e) hf[k][e] += v2[e] - v1[e];
        } else if (changed) {
            level = 0;
        }
        memcpy(zd, znew, nz * sizeof(double));
        memcpy(pa + np, zd, nz * sizeof(double));
        memcpy(zd_log + (size_t)i * nz, zd, nz * sizeof(double));
        for (int s = 0; s < substeps && !status; ++s) {
            const size_t row = (size_t)i * substeps + s;
            double t = tk + (s * steps) * h;
            const double *out_arg[5] = {&t, x, zd, u, p}, *f0_arg[5] = {&t, x, NULL, pa, NULL};
            memcpy(x_log + row * nx, x, nx * sizeof(double));
            ++calls[0];
            if (call(outputs, &ws, out_arg, 5, y_log + row * ny, f0)) { status = 1 + i; break; }
            for (int j = 0; j < steps; ++j) {
                const int split = plan[row * steps + j];
                t = tk + (s * steps + j) * h;
                if (P.S && pulse_edge_at(&P, zd, t, edge_width(t, h))) { /* f0 on the step's side of the edge */
                    double t_in = t + 2 * edge_width(t, h);
                    const double *arg[5] = {&t_in, x, NULL, pa, NULL};
                    ++calls[1];
                    if (call(ode, &ws, arg, 5, f0, NULL)) { status = 1 + i; break; }
                    pulse_smooth(&P, nx, zd, t_in, f0);
                } else if (j > 0) {
                    ++calls[1];
                    if (call(ode, &ws, f0_arg, 5, f0, NULL)) { status = 1 + i; break; }
                    if (forced(&P)) pulse_smooth(&P, nx, zd, t, f0);
                } else if (forced(&P)) {
                    pulse_smooth(&P, nx, zd, t, f0);
                }
                if (control && level > 0 && fabs(h_hist - h) > 1e-9 * h) /* the step changed: the history follows */
                    level = history_convert(h_hist, h, level, hx, hf);
                h_hist = h;
                if (split > 0) { /* ETD2RK steps from kink to kink (split_pieces), the history restarts */
                    const double t_step = t;
                    for (int from = 0, code = split; from < q && !status; code /= q) {
                        const int to = code ? code % q : q;
                        const double hp = (to == q ? h : h * to / q) - h * from / q;
                        if (from > 0) { /* f0 at the piece's start, on its side of a pulse edge there */
                            double t_in = t;
                            if (P.S && pulse_edge_at(&P, zd, t, edge_width(t, h))) t_in += 2 * edge_width(t, h);
                            const double *mid_arg[5] = {&t_in, x, NULL, pa, NULL};
                            ++calls[1];
                            if (call(ode, &ws, mid_arg, 5, f0, NULL)) { status = 1 + i; break; }
                            if (forced(&P)) pulse_smooth(&P, nx, zd, t_in, f0);
                        }
                        const int run = forced(&P) ? pulse_integral(&P, nx, zd, t, hp, to - from, I) : 0;
                        if (rk_step(fractions + (size_t)(to - from) * 3 * nn, nx, t, hp, x, f0, v1, v2, pa, &ws, calls,
                                    &P, zd, run ? I : NULL)) { status = 1 + i; break; }
                        from = to;
                        t = t_step + h * from / q;
                    }
                    if (status) break;
                    level = 0;
                    continue;
                }
                const int running = forced(&P) ? pulse_integral(&P, nx, zd, t, h, q, I) : 0;
                if (running == 1) { /* an edge in the step: ETD2RK across it, the history restarts */
                    if (rk_step(full, nx, t, h, x, f0, v1, v2, pa, &ws, calls, &P, zd, I)) { status = 1 + i; break; }
                    level = 0;
                    continue;
                }
                if (split == 0) level = 0;
                memcpy(x_start, x, nx * sizeof(double));
                const double *x1 = hx[0], *x2 = hx[1], *x3 = hx[2], *f1 = hf[0], *f2 = hf[1], *f3 = hf[2];
                const int multistep = level >= 2 || (level == 1 && !control);
                if (level >= 2) {
                    for (int e = 0; e < nx; ++e) {
                        const double d = x[e] - x1[e], D = d - (x1[e] - x2[e]);
                        const double df = f0[e] - f1[e], D2f = df - (f1[e] - f2[e]);
                        v1[e] = f0[e] - (d + 0.5 * D) / h;
                        v2[e] = df + 0.5 * D2f - D / h;
                        v3[e] = D2f;
                        x[e] += d + D;
                    }
                    add_matvec3(nx, P1, v1, P2, v2, P3, v3, x);
                    if (control && (level >= 3 || restart_pending)) { /* the local error estimate (weighted RMS) */
                        if (level >= 3) { /* ETD4 - ETD3 = G3 (D3f - A D3x) */
                            for (int e = 0; e < nx; ++e) {
                                v1[e] = f0[e] - 3.0 * (f1[e] - f2[e]) - f3[e];
                                v2[e] = -(x_start[e] - 3.0 * (x1[e] - x2[e]) - x3[e]);
                            }
                        } else { /* after a restart's ETD2RK and ETD2 steps: ETD3 - ETD2 = G2 (D2f - A D2x), theirs */
                            for (int e = 0; e < nx; ++e) {
                                v1[e] = f0[e] - 2.0 * f1[e] + f2[e];
                                v2[e] = -(x_start[e] - 2.0 * x1[e] + x2[e]);
                            }
                        }
                        memset(est, 0, nx * sizeof(double));
                        add_matvec2(nx, level >= 3 ? G3 : G2, v1, level >= 3 ? G3A : G2A, v2, est);
                        double sum = 0.0;
                        for (int e = 0; e < nx; ++e) {
                            const double r = est[e] / (reltol * fabs(x_start[e]) + abstol);
                            sum += r * r;
                        }
                        double err = sqrt(sum / nx);
                        if (level == 2) { /* the restart's error: fewer substeps next time, or more */
                            restart_pending = 0;
                            err *= RESTART_SHARE / ((double)restart_nr * restart_nr);
                            if (!(err <= 1.0) && restart_nr < MOST_RESTART_SUBSTEPS) {
                                n_r = 2 * restart_nr, more = 1;
                                if (restart_here) local_retry = 1;
                                else err = 1.0; /* the restart began in the tick before: taken as it was */
                            } else if (4.0 * err < RESTART_FEWER && restart_nr > 1) {
                                fewer = 1; /* from the next tick on, so that n_r never falls within a tick */
                            }
                        }
                        if (err > err_log[i]) err_log[i] = err;
                        if (!(err <= 1.0)) { rejected = 1; break; }
                    }
                } else if (level == 1 && !control) {
                    for (int e = 0; e < nx; ++e) {
                        const double d = x[e] - x1[e];
                        v1[e] = f0[e] - d / h;
                        v2[e] = f0[e] - f1[e];
                        x[e] += d;
                    }
                    add_matvec2(nx, P1, v1, P2, v2, x);
                } else if (control) { /* a restart's two steps: ETD2RK in n_r substeps each */
                    if (level == 0) restart_here = 1, restart_nr = n_r, restart_pending = 1;
                    if (rk_substeps(full, fractions, q, restart_nr, nx, t, h, x, f0, v1, v2, fs, pa, &ws, calls, &P, zd,
                                    I)) {
                        status = 1 + i;
                        break;
                    }
                } else if (rk_step(full, nx, t, h, x, f0, v1, v2, pa, &ws, calls, &P, zd, running ? I : NULL)) {
                    status = 1 + i;
                    break;
                }
                if (running && multistep) /* the multistep steps add the pulses */
                    for (int e = 0; e < nx; ++e) x[e] += I[e];
                double *oldest = hx[HISTORY - 1]; /* shift the history: x_start, f0 the newest */
                for (int k = HISTORY - 1; k > 0; --k) hx[k] = hx[k - 1];
                hx[0] = x_start, x_start = oldest;
                oldest = hf[HISTORY - 1];
                for (int k = HISTORY - 1; k > 0; --k) hf[k] = hf[k - 1];
                hf[0] = oldest;
                memcpy(hf[0], f0, nx * sizeof(double));
                level = level < depth ? level + 1 : depth;
            }
            if (rejected) break;
        }
        if (rejected) { /* back to the start of tick i, before its update */
            memcpy(x, saved, nx * sizeof(double));
            for (int k = 0; k < HISTORY; ++k) {
                memcpy(hx[k], saved + (1 + k) * nx, nx * sizeof(double));
                memcpy(hf[k], saved + (1 + HISTORY + k) * nx, nx * sizeof(double));
            }
            memcpy(zd, saved + (1 + n_hist) * nx, nz * sizeof(double));
            level = level_saved;
            h_hist = h_hist_saved;
            restart_nr = restart_nr_saved;
            restart_pending = pending_saved;
            stop[0] = i;
            stop[1] = local_retry;
            break;
        }
        if (fewer && !more) n_r /= 2;
    }
    if (!status) {
        history[0] = restart_pending ? -level : level;
        history[1] = h_hist;
        history[2] = n_r;
        history[3] = restart_nr;
        for (int k = 0; k < HISTORY; ++k) {
            memcpy(history + HISTORY_HEADER + k * nx, hx[k], nx * sizeof(double));
            memcpy(history + HISTORY_HEADER + (HISTORY + k) * nx, hf[k], nx * sizeof(double));
        }
    }
    workspace_free(&ws);
    free(buf);
    return status;
}

/* The tick loop with error control (see the top) and the history of etd_loop, HISTORY_HEADER + 12 n_x values:
 * `full` also holds G3, G3 A, G2 and G2 A after P1, R, P2, P3; tol = (reltol,
 * abstol); err_log (n_ticks) gets each tick's largest error estimate; stop[0] the tick at whose start the loop
 * stopped because an estimate exceeded 1 (-1: it ran all n_ticks), stop[1] 1 if the loop takes that tick again
 * with more restart substeps itself (the caller then changes nothing). tol[0] = 0: fixed steps, no control.
 * The kinematic drivers: driver_ints = (D, n_runs, then the driver of each run), driver_omega (D), driver_v
 * (D x n_x), driver_forcing ((q + 1) x D x 2 x n_x: S, C of the step lengths j h / q), runs = (starts, ends,
 * amplitudes), n_runs each. */
int csisynth_etd_controlled(const double *full, const double *fractions, int q, const int *plan, const int *held,
                            double base_tick, int substeps, int steps, long k0, int n_ticks, double *x, double *zd,
                            double *history, const double *u, const double *p, double *x_log, double *y_log,
                            double *zd_log, long *calls, const int *pulse_ints, const double *pulse_d,
                            const double *pulse_B, const double *pulse_table, double pulse_hq, const double *tol,
                            double *err_log, long *stop, const int *driver_ints, const double *driver_omega,
                            const double *driver_v, const double *driver_forcing, const double *runs) {
    return etd_loop(full, fractions, q, plan, held, base_tick, substeps, steps, k0, n_ticks, x, zd, history, u, p,
                    x_log, y_log, zd_log, calls, pulse_ints, pulse_d, pulse_B, pulse_table, pulse_hq, tol, err_log,
                    stop, driver_ints, driver_omega, driver_v, driver_forcing, runs);
}
