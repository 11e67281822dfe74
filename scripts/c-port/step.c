/* A hand-written C port of fmc's step, for the speed comparison of docs/performance.md ("Ports
 * of the step"). It is the same work as scripts/jax-bench: the paper's step (docs/model.md §2-9:
 * IAPF, obstacles with the auxiliary term, consensus, NSB fusion, the orders (32) with the
 * autopilot and its limits, every metric of §9), read from a scenario that scripts/c-bench
 * converts from `fmc bench --export FILE`. Written as one writes such code in C: rollouts in
 * lanes (structures of arrays, LANES rollouts a block, the lane loop innermost under
 * `#pragma omp simd`, conditionals as selects), blocks spread over the cores by OpenMP, libm's
 * functions from glibc's vector math library (below), compiled with -O3 -march=native -fopenmp
 * -fno-math-errno -fno-trapping-math (neither changes a result; they let the calls and selects
 * vectorize) and no -ffast-math (which would change the results the check compares). The all-pairs metrics are dense (n(n-1)/2 pairs a sample), as in
 * the JAX port.
 *
 *   step INPUT check                 flies the file's rollouts, one line of raw metrics each
 *   step INPUT bench ROLLOUTS REPEATS  a warm-up and REPEATS timed runs of ROLLOUTS rollouts
 *
 * REAL is double unless built with -DREAL_F32. */
#include <float.h>
#include <math.h>
#include <omp.h>
#include <stdio.h>
#include <stdlib.h>
#include <string.h>

#ifdef REAL_F32
typedef float real;
#define SQRT sqrtf
#define EXP expf
#define EXPM1 expm1f
#define ATAN2 atan2f
#define HYPOT hypotf
#define SIN sinf
#define COS cosf
#define FABS fabsf
#else
typedef double real;
#define SQRT sqrt
#define EXP exp
#define EXPM1 expm1
#define ATAN2 atan2
#define HYPOT hypot
#define SIN sin
#define COS cos
#define FABS fabs
#endif

/* libm's functions as glibc's vector math library (libmvec) has them, so that the lane loops
 * vectorize: what glibc's own headers declare under -ffast-math, declared here without it (its
 * other assumptions would change the results). Build with -DSCALAR_MATH for scalar libm calls. */
#if defined(__x86_64__) && defined(__GLIBC__) && !defined(SCALAR_MATH)
#define VMATH __attribute__((simd("notinbranch")))
VMATH double exp(double);
VMATH double expm1(double);
VMATH double atan2(double, double);
VMATH double hypot(double, double);
VMATH double sin(double);
VMATH double cos(double);
VMATH float expf(float);
VMATH float expm1f(float);
VMATH float atan2f(float, float);
VMATH float hypotf(float, float);
VMATH float sinf(float);
VMATH float cosf(float);
#endif

/* cos behind a call the compiler does not inline: next to sin of the same argument GCC would
 * merge the two into one sincos call, which has no vector form (the loop would stay scalar). */
#if defined(VMATH)
__attribute__((simd("notinbranch"), noinline, const)) static real cos_apart(real x) { return COS(x); }
#else
static real cos_apart(real x) { return COS(x); }
#endif

#define LANES 16
#define NSB_EPS ((real)1e-12)
/* The finite range of docs/model.md: |x| <= f32::MAX in both precisions. */
#define FINITE_LIMIT ((real)FLT_MAX)

enum { P_DT, P_TAU, P_R1, P_R2, P_DMAX, P_DMIN, P_VSAT, P_BOC, P_C, P_GAMMA, P_ODMIN, P_ODMAX,
       P_OBOC, P_OC, P_VMIN, P_VMAX, P_THETA, P_ANMAX, P_ATMAX, P_COLL, NPARAMS };

typedef struct {
    int n, steps, m, edges, iapf, aux, nsb, active, final_from, settle_from, starts;
    double dt;
    real p[NPARAMS];
    int *row_start, *src;
    real *w, *k, *off; /* off: 3 per edge */
    double *pos, *vel, *obst; /* per start: 3n, 3n, 7m (center, radius, velocity) */
} Scen;

/* One rollout's raw metrics (scripts/port_check.py, records_from). */
typedef struct {
    int ok, done, coll, safe, hits, viol, at_start[4], fe_final_n;
    long last_close;
    real min_sep, min_clear, fe_sq, fe_final, fe_max, fe_last;
    real *uav_min, *effort, *msd;
} Out;

static void die(const char *what) {
    fprintf(stderr, "c-port step: %s\n", what);
    exit(2);
}

static double rd(FILE *f) {
    char buf[64];
    if (fscanf(f, "%63s", buf) != 1) die("the input file ends early");
    char *end;
    double x = strtod(buf, &end);
    if (*end) die("the input file holds something that is not a number");
    return x;
}

static void *alloc(size_t bytes) {
    void *p = calloc(1, bytes ? bytes : 1);
    if (!p) die("out of memory");
    return p;
}

static Scen load(const char *path) {
    FILE *f = fopen(path, "r");
    if (!f) die("cannot open the input file");
    Scen s;
    s.n = (int)rd(f); s.steps = (int)rd(f); s.m = (int)rd(f); s.edges = (int)rd(f);
    s.iapf = (int)rd(f); s.aux = (int)rd(f); s.nsb = (int)rd(f); s.active = (int)rd(f);
    s.final_from = (int)rd(f); s.settle_from = (int)rd(f);
    double p[NPARAMS];
    for (int i = 0; i < NPARAMS; i++) p[i] = rd(f), s.p[i] = (real)p[i];
    s.dt = p[P_DT];
    s.row_start = alloc(sizeof(int) * (s.n + 1));
    for (int i = 0; i <= s.n; i++) s.row_start[i] = (int)rd(f);
    s.src = alloc(sizeof(int) * s.edges);
    s.w = alloc(sizeof(real) * s.edges); s.k = alloc(sizeof(real) * s.edges);
    s.off = alloc(sizeof(real) * 3 * s.edges);
    for (int e = 0; e < s.edges; e++) {
        s.src[e] = (int)rd(f); s.w[e] = (real)rd(f); s.k[e] = (real)rd(f);
        for (int c = 0; c < 3; c++) s.off[3 * e + c] = (real)rd(f);
    }
    s.starts = (int)rd(f);
    s.pos = alloc(sizeof(double) * 3 * s.n * s.starts);
    s.vel = alloc(sizeof(double) * 3 * s.n * s.starts);
    s.obst = alloc(sizeof(double) * 7 * s.m * s.starts);
    for (int r = 0; r < s.starts; r++) {
        for (int i = 0; i < 3 * s.n; i++) s.pos[3 * s.n * r + i] = rd(f);
        for (int i = 0; i < 3 * s.n; i++) s.vel[3 * s.n * r + i] = rd(f);
        for (int i = 0; i < 7 * s.m; i++) s.obst[7 * s.m * r + i] = rd(f);
    }
    fclose(f);
    return s;
}

/* e^{-d/c} / expm1((d_min - d)/c)^2: the overflow-free g of docs/model.md §2. */
static inline real g_pot(real d, real dmin, real c) {
    real m = EXPM1((dmin - d) / c);
    return EXP(-d / c) / (m * m);
}

static inline real clip(real x, real lo, real hi) { return x < lo ? lo : (x > hi ? hi : x); }

/* Index of component c of UAV i, lane l, in a block's structure of arrays. */
#define AT(i, c) ((((size_t)(i)) * 3 + (c)) * LANES)

typedef struct {
    real *pos, *vel, *npos, *nvel, *vt, *P, *af, *eff, *oc, *orad, *ov;
    /* accumulators, per lane */
    real min_sep[LANES], min_clear[LANES], fe_sq[LANES], fe_final[LANES], fe_max[LANES],
        fe_last[LANES];
    int coll[LANES], safe[LANES], hits[LANES], viol[LANES], fe_final_n[LANES], ok[LANES],
        done[LANES], at_start[4][LANES];
    long last_close[LANES];
    real *uav_min, *effort, *msd; /* n × LANES */
    unsigned char *fc, *fs, *fi, *fo; /* pairs × LANES, n·m × LANES */
} Block;

static void block_alloc(const Scen *s, Block *b) {
    size_t v = sizeof(real) * 3 * s->n * LANES, pairs = (size_t)s->n * (s->n - 1) / 2;
    b->pos = alloc(v); b->vel = alloc(v); b->npos = alloc(v); b->nvel = alloc(v);
    b->vt = alloc(v); b->P = alloc(v); b->af = alloc(v);
    b->eff = alloc(sizeof(real) * s->n * LANES);
    b->oc = alloc(sizeof(real) * 3 * s->m * LANES); b->ov = alloc(sizeof(real) * 3 * s->m * LANES);
    b->orad = alloc(sizeof(real) * s->m * LANES);
    b->uav_min = alloc(sizeof(real) * s->n * LANES);
    b->effort = alloc(sizeof(real) * s->n * LANES);
    b->msd = alloc(sizeof(real) * s->n * LANES);
    b->fc = alloc(pairs * LANES); b->fs = alloc(pairs * LANES);
    b->fi = alloc((size_t)s->n * s->m * LANES); b->fo = alloc((size_t)s->n * s->m * LANES);
}

static void block_free(Block *b) {
    void *ps[] = {b->pos, b->vel, b->npos, b->nvel, b->vt, b->P, b->af, b->eff, b->oc, b->ov,
                  b->orad, b->uav_min, b->effort, b->msd, b->fc, b->fs, b->fi, b->fo};
    for (size_t i = 0; i < sizeof ps / sizeof ps[0]; i++) free(ps[i]);
}

/* Stages 1-2: IAPF (9), NSB rows (28), consensus (22) over each receiver's row; the obstacles
 * (12)-(15) with the auxiliary term, their centres at t_prev. */
static void terms(const Scen *s, Block *b, real t_prev) {
    const real *p = s->p;
    const real *restrict pos = b->pos, *restrict vel = b->vel;
    real *restrict vt = b->vt, *restrict P = b->P, *restrict af = b->af;
    memset(vt, 0, sizeof(real) * 3 * s->n * LANES);
    memset(P, 0, sizeof(real) * 3 * s->n * LANES);
    memset(af, 0, sizeof(real) * 3 * s->n * LANES);
    const real r1 = p[P_R1], r2 = p[P_R2], dmax = p[P_DMAX], dmin = p[P_DMIN], vsat = p[P_VSAT],
               boc = p[P_BOC], c = p[P_C], g = p[P_GAMMA], odmin = p[P_ODMIN], odmax = p[P_ODMAX],
               oboc = p[P_OBOC], oc = p[P_OC];
    const int iapf = s->iapf, active = s->active, aux = s->aux;
    for (int i = 0; i < s->n; i++) {
        for (int e = s->row_start[i]; e < s->row_start[i + 1]; e++) {
            int j = s->src[e];
            real w = s->w[e], kk = s->k[e], zs = i < j ? (real)1 : (real)-1;
            real ox = s->off[3 * e], oy = s->off[3 * e + 1], oz = s->off[3 * e + 2];
#pragma omp simd
            for (int l = 0; l < LANES; l++) {
                real rx = pos[AT(i, 0) + l] - pos[AT(j, 0) + l];
                real ry = pos[AT(i, 1) + l] - pos[AT(j, 1) + l];
                real rz = pos[AT(i, 2) + l] - pos[AT(j, 2) + l];
                real d = SQRT(rx * rx + ry * ry + rz * rz);
                int away = d > 0;
                real inv = (real)1 / (away ? d : (real)1);
                real ux = away ? rx * inv : 0, uy = away ? ry * inv : 0, uz = away ? rz * inv : zs;
                int field = (d <= r1) | ((d > r2) & (d <= dmax));
                real gp = g_pot(d, dmin, c);
                real mag = d <= dmin ? w * vsat : field ? w * (boc * gp - kk * d) : 0;
                mag = iapf ? mag : 0;
                vt[AT(i, 0) + l] += ux * mag;
                vt[AT(i, 1) + l] += uy * mag;
                vt[AT(i, 2) + l] += uz * mag;
                int act = active == 0 ? d <= r1 : active == 1 ? field : 1;
                real pw = act ? w : 0;
                P[AT(i, 0) + l] += ux * pw;
                P[AT(i, 1) + l] += uy * pw;
                P[AT(i, 2) + l] += uz * pw;
                af[AT(i, 0) + l] -= ((rx - ox) + (vel[AT(i, 0) + l] - vel[AT(j, 0) + l]) * g) * w;
                af[AT(i, 1) + l] -= ((ry - oy) + (vel[AT(i, 1) + l] - vel[AT(j, 1) + l]) * g) * w;
                af[AT(i, 2) + l] -= ((rz - oz) + (vel[AT(i, 2) + l] - vel[AT(j, 2) + l]) * g) * w;
            }
        }
        for (int o = 0; o < s->m; o++) {
#pragma omp simd
            for (int l = 0; l < LANES; l++) {
                real cx = b->oc[AT(o, 0) + l] + b->ov[AT(o, 0) + l] * t_prev;
                real cy = b->oc[AT(o, 1) + l] + b->ov[AT(o, 1) + l] * t_prev;
                real cz = b->oc[AT(o, 2) + l] + b->ov[AT(o, 2) + l] * t_prev;
                real rx = pos[AT(i, 0) + l] - cx, ry = pos[AT(i, 1) + l] - cy, rz = pos[AT(i, 2) + l] - cz;
                real r = SQRT(rx * rx + ry * ry + rz * rz);
                int away = r > 0;
                real inv = (real)1 / (away ? r : (real)1);
                real ux = away ? rx * inv : 0, uy = away ? ry * inv : 0, uz = away ? rz * inv : 1;
                real d_o = r - b->orad[o * LANES + l];
                real vclose = -((vel[AT(i, 0) + l] - b->ov[AT(o, 0) + l]) * ux +
                                (vel[AT(i, 1) + l] - b->ov[AT(o, 1) + l]) * uy +
                                (vel[AT(i, 2) + l] - b->ov[AT(o, 2) + l]) * uz);
                int closing = aux & (vclose > 0);
                real ek = EXP((real)-1 / (closing ? vclose : (real)1));
                real kaux = closing ? ek : 0;
                real gp = g_pot(d_o, odmin, oc);
                real mag = d_o <= odmin ? vsat : d_o <= odmax ? ((real)1 + kaux) * oboc * gp : 0;
                vt[AT(i, 0) + l] += ux * mag;
                vt[AT(i, 1) + l] += uy * mag;
                vt[AT(i, 2) + l] += uz * mag;
            }
        }
    }
}

/* Stages 3-4: saturation (17), NSB projection (24), the orders (32), the autopilot's limited
 * acceleration, semi-implicit Euler. */
static void fuse_integrate(const Scen *s, Block *b) {
    const real *p = s->p;
    const real inv_tau = (real)1 / p[P_TAU], dt = p[P_DT];
    const int nsb = s->nsb;
    const real vsat = p[P_VSAT], tau = p[P_TAU], vmin = p[P_VMIN], vmax = p[P_VMAX], thmax = p[P_THETA],
               anmax = p[P_ANMAX], atmax = p[P_ATMAX];
    const real *restrict vel = b->vel, *restrict pos = b->pos, *restrict vtv = b->vt,
               *restrict Pv = b->P, *restrict afv = b->af;
    real *restrict nvel = b->nvel, *restrict npos = b->npos, *restrict eff = b->eff;
    for (int i = 0; i < s->n; i++) {
#pragma omp simd
        for (int l = 0; l < LANES; l++) {
            real vx = vel[AT(i, 0) + l], vy = vel[AT(i, 1) + l], vz = vel[AT(i, 2) + l];
            real tx = vtv[AT(i, 0) + l], ty = vtv[AT(i, 1) + l], tz = vtv[AT(i, 2) + l];
            /* Each conditional scaling is a factor that is 1 where it does not apply (x · 1 = x). */
            real nv = SQRT(tx * tx + ty * ty + tz * tz);
            real qs = nv > vsat ? vsat / (nv > 0 ? nv : (real)1) : (real)1;
            tx *= qs, ty *= qs, tz *= qs;
            real fx = afv[AT(i, 0) + l] * tau, fy = afv[AT(i, 1) + l] * tau,
                 fz = afv[AT(i, 2) + l] * tau;
            {
                real px = Pv[AT(i, 0) + l], py = Pv[AT(i, 1) + l], pz = Pv[AT(i, 2) + l];
                real pp = px * px + py * py + pz * pz;
                int proj = nsb & !(pp < NSB_EPS);
                real q = (px * fx + py * fy + pz * fz) / (proj ? pp : (real)1);
                fx = proj ? fx - px * q : fx, fy = proj ? fy - py * q : fy, fz = proj ? fz - pz * q : fz;
            }
            real cx = vx + tx + fx, cy = vy + ty + fy, cz = vz + tz + fz;
            int in_range = (FABS(cx) <= FINITE_LIMIT) & (FABS(cy) <= FINITE_LIMIT) & (FABS(cz) <= FINITE_LIMIT);
            real speed = clip(SQRT(cx * cx + cy * cy + cz * cz), vmin, vmax);
            real h = HYPOT(cx, cy);
            real az_ = ATAN2(cy, cx);
            real psi = h > 0 ? az_ : 0;
            real theta = clip(ATAN2(cz, h), -thmax, thmax);
            real st = SIN(theta), ct = cos_apart(theta), sp = SIN(psi), cp = cos_apart(psi);
            real qx = speed * ct * cp, qy = speed * ct * sp, qz = speed * st;
            /* An order out of the finite range is NaN (as an addition: GCC 12 keeps a select of a
             * NaN constant here as a branch). */
            real bad = in_range ? (real)0 : (real)NAN;
            qx += bad, qy += bad, qz += bad;
            real ax = (qx - vx) * inv_tau, ay = (qy - vy) * inv_tau, az = (qz - vz) * inv_tau;
            real sv = SQRT(vx * vx + vy * vy + vz * vz);
            real is = (real)1 / (sv > 0 ? sv : (real)1);
            real hx = vx * is, hy = vy * is, hz = vz * is;
            real at = ax * hx + ay * hy + az * hz;
            real nx = ax - hx * at, ny = ay - hy * at, nz = az - hz * at;
            real ann = SQRT(nx * nx + ny * ny + nz * nz);
            real qn = ann > anmax ? anmax / (ann > 0 ? ann : (real)1) : (real)1;
            nx *= qn, ny *= qn, nz *= qn;
            real atc = clip(at, -atmax, atmax);
            real na = SQRT(ax * ax + ay * ay + az * az);
            real ra = na > atmax ? atmax / (na > 0 ? na : (real)1) : (real)1;
            int moving = sv > 0;
            real gx = moving ? hx * atc + nx : ax * ra, gy = moving ? hy * atc + ny : ay * ra,
                 gz = moving ? hz * atc + nz : az * ra;
            real wx = vx + gx * dt, wy = vy + gy * dt, wz = vz + gz * dt;
            real s2 = SQRT(wx * wx + wy * wy + wz * wz);
            /* Above the band: v · v_max/|v|; below: v · v_min/|v|, or the order's direction at rest. */
            int fast = s2 > vmax, slow = !fast & (s2 < vmin), rest = slow & !(s2 > 0);
            real qv = fast ? vmax / (s2 > 0 ? s2 : (real)1) : slow & !rest ? vmin / (s2 > 0 ? s2 : (real)1) : (real)1;
            real qo = vmin / SQRT(qx * qx + qy * qy + qz * qz);
            wx = rest ? qx * qo : wx * qv, wy = rest ? qy * qo : wy * qv, wz = rest ? qz * qo : wz * qv;
            nvel[AT(i, 0) + l] = wx, nvel[AT(i, 1) + l] = wy, nvel[AT(i, 2) + l] = wz;
            npos[AT(i, 0) + l] = pos[AT(i, 0) + l] + wx * dt;
            npos[AT(i, 1) + l] = pos[AT(i, 1) + l] + wy * dt;
            npos[AT(i, 2) + l] = pos[AT(i, 2) + l] + wz * dt;
            eff[i * LANES + l] = SQRT(gx * gx + gy * gy + gz * gz);
        }
    }
}

/* ok[l] &= every position and velocity of lane l within the finite range. */
static void keep_in_range(const Scen *s, const real *pos, const real *vel, int *ok) {
    for (int i = 0; i < 3 * s->n; i++)
#pragma omp simd
        for (int l = 0; l < LANES; l++)
            ok[l] &= (FABS(pos[(size_t)i * LANES + l]) <= FINITE_LIMIT) & (FABS(vel[(size_t)i * LANES + l]) <= FINITE_LIMIT);
}

/* Stage 5: the metrics of one sample (every pair, dense; obstacles; neighbours; formation error;
 * speeds), applied to the lanes with live[l] (a lane that left the finite range keeps its
 * accumulators as they were). */
static void observe(const Scen *s, Block *b, long step, real t, const int *live) {
    const real *p = s->p;
    const real *restrict pos = b->pos, *restrict vel = b->vel;
    const int n = s->n;
    real *restrict min_sep = b->min_sep, *restrict uav_min = b->uav_min, *restrict min_clear = b->min_clear;
    int *restrict coll = b->coll, *restrict safe = b->safe, *restrict hits = b->hits, *restrict viol = b->viol;
    const real *restrict oc = b->oc, *restrict ov = b->ov, *restrict orad = b->orad;
    size_t pair = 0;
    for (int i = 0; i < n; i++) {
        for (int j = i + 1; j < n; j++, pair++) {
            unsigned char *fc = b->fc + pair * LANES, *fs = b->fs + pair * LANES;
#pragma omp simd
            for (int l = 0; l < LANES; l++) {
                real dx = pos[AT(i, 0) + l] - pos[AT(j, 0) + l], dy = pos[AT(i, 1) + l] - pos[AT(j, 1) + l],
                     dz = pos[AT(i, 2) + l] - pos[AT(j, 2) + l];
                real d = SQRT(dx * dx + dy * dy + dz * dz);
                int bc = d < p[P_COLL], bs = d < p[P_DMIN];
                int on = live[l];
                min_sep[l] = on & (d < min_sep[l]) ? d : min_sep[l];
                uav_min[i * LANES + l] = on & (d < uav_min[i * LANES + l]) ? d : uav_min[i * LANES + l];
                uav_min[j * LANES + l] = on & (d < uav_min[j * LANES + l]) ? d : uav_min[j * LANES + l];
                coll[l] += on & bc & (fc[l] == 0);
                safe[l] += on & bs & (fs[l] == 0);
                /* The flags as arithmetic, not conditional stores (bytes have no masked store). */
                fc[l] = (unsigned char)((on & bc) | ((!on) & fc[l]));
                fs[l] = (unsigned char)((on & bs) | ((!on) & fs[l]));
            }
        }
    }
    for (int i = 0; i < n; i++) {
        for (int o = 0; o < s->m; o++) {
            unsigned char *fi = b->fi + ((size_t)i * s->m + o) * LANES, *fo = b->fo + ((size_t)i * s->m + o) * LANES;
#pragma omp simd
            for (int l = 0; l < LANES; l++) {
                real cx = oc[AT(o, 0) + l] + ov[AT(o, 0) + l] * t;
                real cy = oc[AT(o, 1) + l] + ov[AT(o, 1) + l] * t;
                real cz = oc[AT(o, 2) + l] + ov[AT(o, 2) + l] * t;
                real rx = pos[AT(i, 0) + l] - cx, ry = pos[AT(i, 1) + l] - cy, rz = pos[AT(i, 2) + l] - cz;
                real d_o = SQRT(rx * rx + ry * ry + rz * rz) - orad[o * LANES + l];
                int inside = d_o <= 0, below = d_o <= p[P_ODMIN], on = live[l];
                min_clear[l] = on & (d_o < min_clear[l]) ? d_o : min_clear[l];
                hits[l] += on & inside & (fi[l] == 0);
                viol[l] += on & below & (fo[l] == 0);
                fi[l] = (unsigned char)((on & inside) | ((!on) & fi[l]));
                fo[l] = (unsigned char)((on & below) | ((!on) & fo[l]));
            }
        }
    }
    real close[LANES], dev[LANES], mean[LANES];
    for (int l = 0; l < LANES; l++) close[l] = 0, dev[l] = 0, mean[l] = 0;
    for (int i = 0; i < n; i++) {
        for (int e = s->row_start[i]; e < s->row_start[i + 1]; e++) {
            int j = s->src[e];
            real ox = s->off[3 * e], oy = s->off[3 * e + 1], oz = s->off[3 * e + 2];
#pragma omp simd
            for (int l = 0; l < LANES; l++) {
                real dx = pos[AT(i, 0) + l] - pos[AT(j, 0) + l], dy = pos[AT(i, 1) + l] - pos[AT(j, 1) + l],
                     dz = pos[AT(i, 2) + l] - pos[AT(j, 2) + l];
                close[l] = SQRT(dx * dx + dy * dy + dz * dz) <= p[P_R1] ? 1 : close[l];
                real ex = dx - ox, ey = dy - oy, ez = dz - oz;
                dev[l] += ex * ex + ey * ey + ez * ez;
            }
        }
    }
    for (int i = 0; i < n; i++) {
#pragma omp simd
        for (int l = 0; l < LANES; l++) {
            real vx = vel[AT(i, 0) + l], vy = vel[AT(i, 1) + l], vz = vel[AT(i, 2) + l];
            mean[l] += SQRT(vx * vx + vy * vy + vz * vz);
        }
    }
    for (int l = 0; l < LANES; l++) {
        if (!live[l]) continue;
        real fe = s->edges ? SQRT(dev[l] / (real)s->edges) : 0;
        if (close[l] != 0) b->last_close[l] = step;
        b->fe_last[l] = fe;
        b->fe_sq[l] += fe * fe;
        if (step >= s->final_from) b->fe_final[l] += fe, b->fe_final_n[l] += 1;
        if (step >= s->settle_from && fe > b->fe_max[l]) b->fe_max[l] = fe;
        mean[l] /= (real)n;
    }
    for (int i = 0; i < n; i++) {
#pragma omp simd
        for (int l = 0; l < LANES; l++) {
            real vx = vel[AT(i, 0) + l], vy = vel[AT(i, 1) + l], vz = vel[AT(i, 2) + l];
            real dev_s = FABS(SQRT(vx * vx + vy * vy + vz * vz) - mean[l]);
            real *m = &b->msd[i * LANES + l];
            *m = live[l] & (dev_s > *m) ? dev_s : *m;
            b->effort[i * LANES + l] += live[l] ? b->eff[i * LANES + l] * p[P_DT] : 0;
        }
    }
}

/* Flies rollouts first..first+count-1 (start r % starts of the file) to the horizon, one per
 * lane (a short block repeats its last rollout in the spare lanes), into out[0..count). */
static void run_block(const Scen *s, Block *b, long first, int count, Out *out) {
    const int n = s->n, m = s->m;
    size_t pairs = (size_t)n * (n - 1) / 2;
    for (int l = 0; l < LANES; l++) {
        long r = (first + (l < count ? l : count - 1)) % s->starts;
        for (int i = 0; i < n; i++)
            for (int c = 0; c < 3; c++) {
                b->pos[AT(i, c) + l] = (real)s->pos[3 * n * r + 3 * i + c];
                b->vel[AT(i, c) + l] = (real)s->vel[3 * n * r + 3 * i + c];
                b->uav_min[i * LANES + l] = INFINITY, b->effort[i * LANES + l] = 0, b->msd[i * LANES + l] = 0;
                b->eff[i * LANES + l] = 0;
            }
        for (int o = 0; o < m; o++) {
            const double *ob = s->obst + 7 * (size_t)m * r + 7 * o;
            for (int c = 0; c < 3; c++) b->oc[AT(o, c) + l] = (real)ob[c], b->ov[AT(o, c) + l] = (real)ob[4 + c];
            b->orad[o * LANES + l] = (real)ob[3];
        }
        b->min_sep[l] = INFINITY, b->min_clear[l] = INFINITY;
        b->fe_sq[l] = b->fe_final[l] = b->fe_max[l] = b->fe_last[l] = 0;
        b->coll[l] = b->safe[l] = b->hits[l] = b->viol[l] = b->fe_final_n[l] = 0;
        b->last_close[l] = -1;
        b->done[l] = 0;
    }
    memset(b->fc, 0, pairs * LANES); memset(b->fs, 0, pairs * LANES);
    memset(b->fi, 0, (size_t)n * m * LANES); memset(b->fo, 0, (size_t)n * m * LANES);
    int all[LANES];
    for (int l = 0; l < LANES; l++) all[l] = 1;
    observe(s, b, 0, 0, all);
    for (int l = 0; l < LANES; l++) {
        b->at_start[0][l] = b->coll[l], b->at_start[1][l] = b->safe[l];
        b->at_start[2][l] = b->hits[l], b->at_start[3][l] = b->viol[l];
        b->ok[l] = 1;
    }
    keep_in_range(s, b->pos, b->vel, b->ok);
    for (long k = 1; k <= s->steps; k++) {
        real t_prev = (real)((double)(k - 1) * s->dt), t = (real)((double)k * s->dt);
        terms(s, b, t_prev);
        fuse_integrate(s, b);
        real *sw;
        sw = b->pos, b->pos = b->npos, b->npos = sw;
        sw = b->vel, b->vel = b->nvel, b->nvel = sw;
        keep_in_range(s, b->pos, b->vel, b->ok);
        for (int l = 0; l < LANES; l++) b->done[l] = b->ok[l] ? (int)k : b->done[l];
        observe(s, b, k, t, b->ok);
    }
    for (int l = 0; l < count; l++) {
        Out *o = &out[l];
        o->ok = b->ok[l], o->done = b->done[l];
        o->min_sep = b->min_sep[l], o->min_clear = b->min_clear[l];
        o->coll = b->coll[l] - b->at_start[0][l], o->safe = b->safe[l] - b->at_start[1][l];
        o->hits = b->hits[l] - b->at_start[2][l], o->viol = b->viol[l] - b->at_start[3][l];
        for (int q = 0; q < 4; q++) o->at_start[q] = b->at_start[q][l];
        o->last_close = b->last_close[l];
        o->fe_sq = b->fe_sq[l], o->fe_final = b->fe_final[l], o->fe_final_n = b->fe_final_n[l];
        o->fe_max = b->fe_max[l], o->fe_last = b->fe_last[l];
        if (o->uav_min)
            for (int i = 0; i < n; i++)
                o->uav_min[i] = b->uav_min[i * LANES + l], o->effort[i] = b->effort[i * LANES + l],
                o->msd[i] = b->msd[i * LANES + l];
    }
}

/* All rollouts of a run, blocks spread over the threads. */
static void run_all(const Scen *s, long rollouts, Out *out) {
    long blocks = (rollouts + LANES - 1) / LANES;
#pragma omp parallel
    {
        Block b;
        block_alloc(s, &b);
#pragma omp for schedule(dynamic, 1)
        for (long q = 0; q < blocks; q++) {
            long first = q * LANES;
            int count = (int)(rollouts - first < LANES ? rollouts - first : LANES);
            run_block(s, &b, first, count, out + first);
        }
        block_free(&b);
    }
}

static int cmp_double(const void *a, const void *b) {
    double x = *(const double *)a, y = *(const double *)b;
    return (x > y) - (x < y);
}

int main(int argc, char **argv) {
    if (argc < 3) die("usage: step INPUT check | step INPUT bench ROLLOUTS REPEATS");
    Scen s = load(argv[1]);
    if (!strcmp(argv[2], "check")) {
        Out *out = alloc(sizeof(Out) * s.starts);
        for (int r = 0; r < s.starts; r++) {
            out[r].uav_min = alloc(sizeof(real) * s.n);
            out[r].effort = alloc(sizeof(real) * s.n);
            out[r].msd = alloc(sizeof(real) * s.n);
        }
        run_all(&s, s.starts, out);
        for (int r = 0; r < s.starts; r++) {
            Out *o = &out[r];
            printf("%d %d %.17g %d %d %d %d %d %d %d %d %.17g %ld %.17g %.17g %d %.17g %.17g", o->ok,
                   o->done, (double)o->min_sep, o->coll, o->safe, o->hits, o->viol, o->at_start[0],
                   o->at_start[1], o->at_start[2], o->at_start[3], (double)o->min_clear,
                   o->last_close, (double)o->fe_sq, (double)o->fe_final, o->fe_final_n,
                   (double)o->fe_max, (double)o->fe_last);
            for (int i = 0; i < s.n; i++)
                printf(" %.17g %.17g %.17g", (double)o->uav_min[i], (double)o->effort[i], (double)o->msd[i]);
            printf("\n");
        }
        return 0;
    }
    if (!strcmp(argv[2], "bench") && argc == 5) {
        long rollouts = atol(argv[3]);
        int repeats = atoi(argv[4]);
        if (rollouts < 1 || repeats < 1) die("ROLLOUTS and REPEATS must be positive");
        Out *out = alloc(sizeof(Out) * rollouts); /* no per-UAV metrics kept in a timed run */
        double *walls = alloc(sizeof(double) * repeats), check = 0;
        for (int rep = -1; rep < repeats; rep++) {
            double t0 = omp_get_wtime();
            run_all(&s, rollouts, out);
            double wall = omp_get_wtime() - t0;
            if (rep >= 0) walls[rep] = wall;
            for (long r = 0; r < rollouts; r++) check += (double)out[r].min_sep;
        }
        qsort(walls, repeats, sizeof(double), cmp_double);
        printf("{\"threads\": %d, \"lanes\": %d, \"precision\": \"%s\", \"walls_s\": [", omp_get_max_threads(),
               LANES, sizeof(real) == 4 ? "f32" : "f64");
        for (int r = 0; r < repeats; r++) printf("%s%.6f", r ? ", " : "", walls[r]);
        printf("], \"checksum\": %.6g}\n", check);
        return 0;
    }
    die("usage: step INPUT check | step INPUT bench ROLLOUTS REPEATS");
}
