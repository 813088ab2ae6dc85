/* The etd2 tick loop (sim.exponential), compiled into every generated library.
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
 * followed by `steps` ETD2RK steps of h = base_tick / (substeps steps):
 *   f0 = f(t, x);  a = x + P1 f0;  x <- x + R f0 + P2 f(t + h, a)
 * The step matrices P1, R, P2 (n_x x n_x, column-major) come from sim.exponential.step_matrices.
 */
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

/* y += A v for a dense column-major n x n matrix: unit-stride columns, vectorised; on x86-64
 * an AVX2 variant is chosen at load time where the processor has it */
#if defined(__x86_64__) && defined(__GNUC__) && !defined(__clang__)
__attribute__((target_clones("avx2", "default")))
#endif
static void add_matvec(int n, const double *restrict A, const double *restrict v, double *restrict y) {
    for (int j = 0; j < n; ++j) {
        const double vj = v[j], *restrict a = A + (size_t)j * n;
        for (int i = 0; i < n; ++i) y[i] += a[i] * vj;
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

/* Runs ticks k0 .. k0 + n_ticks - 1 from (x, zd), which it leaves at the end of the last tick
 * (undefined after a failure).
 * Writes, per tick, the held discrete state to zd_log (n_ticks x n_zd, row-major) and per
 * output sample the states and outputs at its start to x_log and y_log (n_ticks substeps
 * rows). Returns 0, -1 if out of memory, or 1 + the index of the tick in which a generated
 * function reported failure (logs complete up to the tick before). */
int csisynth_etd2_chunk(const double *P1, const double *R, const double *P2, double base_tick, int substeps,
                        int steps, long k0, int n_ticks, double *x, double *zd, const double *u,
                        const double *p, double *x_log, double *y_log, double *zd_log) {
    long n[6];
    csisynth_sizes(n);
    const int nx = (int)n[0], nz = (int)n[1], nu = (int)n[2], np = (int)n[3], ny = (int)n[4];
    const double h = base_tick / (substeps * steps);
    workspace ws = {0};
    double *buf = malloc((size_t)(3 * nx + 2 * nz + np + nu + 1) * sizeof(double));
    int status = (workspace_alloc(&ws) || !buf) ? -1 : 0;
    double *f0 = buf, *f1 = f0 + nx, *a = f1 + nx, *pa = a + nx, *znew = pa + np + nz + nu;
    if (!status) {
        memcpy(pa, p, np * sizeof(double));
        memcpy(pa + np + nz, u, nu * sizeof(double));
    }
    for (int i = 0; i < n_ticks && !status; ++i) {
        const double tick = (double)(k0 + i), tk = tick * base_tick;
        const double *up_arg[6] = {&tk, &tick, x, zd, u, p};
        if (call(update, &ws, up_arg, 6, znew, NULL)) { status = 1 + i; break; }
        memcpy(zd, znew, nz * sizeof(double));
        memcpy(pa + np, zd, nz * sizeof(double));
        memcpy(zd_log + (size_t)i * nz, zd, nz * sizeof(double));
        for (int s = 0; s < substeps && !status; ++s) {
            const size_t row = (size_t)i * substeps + s;
            double t = tk + (s * steps) * h, t1;
            const double *out_arg[5] = {&t, x, zd, u, p};
            const double *f0_arg[5] = {&t, x, NULL, pa, NULL}, *f1_arg[5] = {&t1, a, NULL, pa, NULL};
            memcpy(x_log + row * nx, x, nx * sizeof(double));
            if (call(outputs, &ws, out_arg, 5, y_log + row * ny, f0)) { status = 1 + i; break; }
            for (int j = 0; j < steps; ++j) {
                t = tk + (s * steps + j) * h;
                t1 = t + h;
                if (j > 0 && call(ode, &ws, f0_arg, 5, f0, NULL)) { status = 1 + i; break; }
                memcpy(a, x, nx * sizeof(double));
                add_matvec(nx, P1, f0, a);
                if (call(ode, &ws, f1_arg, 5, f1, NULL)) { status = 1 + i; break; }
                add_matvec(nx, R, f0, x);
                add_matvec(nx, P2, f1, x);
            }
        }
    }
    workspace_free(&ws);
    free(buf);
    return status;
}
