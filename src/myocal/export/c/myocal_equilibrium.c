/* Isometric equilibrium of myocal Hill muscles: the C twin of myocal.numerics.equilibrium
 * (part of myocal, not generated; the constants MYOCAL_EQ_* come from that Python module
 * through the generated header, so both follow one specification).
 *
 * For activation a and muscle-tendon length Lm, find Lce (in Lceopt) with
 *   g(Lce) = F_SEE(Lm - Lce Lceopt cos(phi)) - cos(phi) (a F1(Lce) + F_PEE(Lce)) = 0   (Vce = 0),
 * g evaluated by the CasADi-generated residual myocal_muscle_isometric.
 *
 * 1. start where the tendon would carry the activation's force: belly length
 *    (Lm - SEEslack (1 + umax sqrt(a))) / Lceopt, a fibre length sqrt(belly+^2 + sin^2 phi0)
 *    for a pennated muscle;
 * 2. bracket [start - w, start + w], w = MYOCAL_EQ_BRACKET_HALF_WIDTH, the lower end never
 *    below MYOCAL_EQ_LOWEST_FIBER_FACTOR sin(phi0) (cos(phi) vanishes at sin(phi0)); w doubles
 *    (at most MYOCAL_EQ_BRACKET_DOUBLINGS times) while an end has the wrong sign; a lower end stuck at
 *    sin(phi0) with g <= 0 (pennated muscle shorter than its SEE slack) is replaced by an upper end with g > 0,
 *    or, if that is negative too, by the first crossing g > 0 -> g < 0 on MYOCAL_EQ_SCAN_INTERVALS intervals;
 * 3. Newton-Raphson safeguarded by bisection (Numerical Recipes' rtsafe): bisect when Newton
 *    leaves the bracket or would not halve the step before last; stop at |g| <= tol or when
 *    the bracket has collapsed to round-off; converged if |g| <= MYOCAL_EQ_ACCEPTED_RESIDUAL.
 */
#include <math.h>
#include "myocal_model.h"
#include "myocal.h"

static int isometric_eval(const double *p, double lce, double a, double lm, double *g, double *dg, double *force) {
  const casadi_real *arg[MYOCAL_ISO_SZ_ARG];
  casadi_real *res[MYOCAL_ISO_SZ_RES];
  casadi_int iw[MYOCAL_ISO_SZ_IW + 1];
  casadi_real w[MYOCAL_ISO_SZ_W + 1];
  arg[0] = &lce; arg[1] = &a; arg[2] = &lm; arg[3] = p;
  res[0] = g; res[1] = dg; res[2] = force;
  return myocal_muscle_isometric(arg, res, iw, w, 0);
}

static double residual_at(const double *p, double lce, double a, double lm) {
  double g, dg, f;
  if (isometric_eval(p, lce, a, lm, &g, &dg, &f)) return NAN;
  return g;
}

int myocal_isometric_equilibrium(const double *p, double a, double lm, double tol, int max_iter,
                                 double *lce, double *force, double *residual) {
  const double lceopt = p[MYOCAL_P_OPTIMAL_FIBER_LENGTH];
  const double slack = p[MYOCAL_P_TENDON_SLACK_LENGTH];
  const double umax = p[MYOCAL_P_TENDON_STRAIN_AT_MAX_FORCE];
  const double sin_phi0 = sin(p[MYOCAL_P_OPTIMAL_PENNATION_ANGLE]);
  const double a_clipped = a < 0.0 ? 0.0 : (a > 1.0 ? 1.0 : a);
  const double belly = (lm - slack * (1.0 + umax * sqrt(a_clipped))) / lceopt;
  const double start = sin_phi0 > 0.0 ? sqrt(pow(belly > 0.0 ? belly : 0.0, 2) + sin_phi0 * sin_phi0) : belly;
  const double lowest = sin_phi0 > 0.0 ? sin_phi0 * MYOCAL_EQ_LOWEST_FIBER_FACTOR : -INFINITY;
  double lo = fmax(start - MYOCAL_EQ_BRACKET_HALF_WIDTH, lowest), hi = start + MYOCAL_EQ_BRACKET_HALF_WIDTH;
  double step = MYOCAL_EQ_BRACKET_HALF_WIDTH, g_lo = residual_at(p, lo, a, lm), g_hi = residual_at(p, hi, a, lm);
  double x, g = NAN, dg, f, newton, previous_step, new_x;
  int k, it, evaluated = 0;
  for (k = 0; k < MYOCAL_EQ_BRACKET_DOUBLINGS; ++k) {
    int need_lo, need_hi;
    if (g_lo <= 0.0 && lo <= lowest && g_hi > 0.0) { lo = hi; g_lo = g_hi; }  /* pennated, Lm < slack */
    need_lo = g_lo <= 0.0 && lo > lowest;
    need_hi = g_hi >= 0.0;
    if (!need_lo && !need_hi) break;
    step *= 2.0;
    if (need_lo) { lo = fmax(start - step, lowest); g_lo = residual_at(p, lo, a, lm); }
    if (need_hi) { hi = start + step; g_hi = residual_at(p, hi, a, lm); }
  }
  if (g_lo <= 0.0 && lo <= lowest && g_hi < 0.0 && isfinite(g_hi)) {
    /* both ends negative, the lower at sin(phi0): first crossing g > 0 -> g < 0 on equal intervals */
    const double top = hi;
    double g_k = 0.0, g_next = residual_at(p, lowest + (top - lowest) * 1.0 / MYOCAL_EQ_SCAN_INTERVALS, a, lm);
    for (k = 1; k < MYOCAL_EQ_SCAN_INTERVALS; ++k) {
      g_k = g_next;
      g_next = residual_at(p, lowest + (top - lowest) * (double)(k + 1) / MYOCAL_EQ_SCAN_INTERVALS, a, lm);
      if (g_k > 0.0 && g_next < 0.0) {
        lo = lowest + (top - lowest) * (double)k / MYOCAL_EQ_SCAN_INTERVALS; g_lo = g_k;
        hi = lowest + (top - lowest) * (double)(k + 1) / MYOCAL_EQ_SCAN_INTERVALS; g_hi = g_next;
        break;
      }
    }
  }
  if (!(g_lo > 0.0 && g_hi < 0.0 && isfinite(g_lo) && isfinite(g_hi))) {
    *lce = NAN; *force = NAN; *residual = NAN;
    return -1;  /* no sign change: no equilibrium bracketed */
  }
  x = fmin(fmax(start, lo), hi);
  previous_step = hi - lo;
  for (it = 1; it <= max_iter; ++it) {
    if (isometric_eval(p, x, a, lm, &g, &dg, &f)) return -2;
    evaluated = 1;  /* g, dg, f belong to x */
    if (fabs(g) <= tol) break;
    if (g > 0.0) lo = x;
    if (g < 0.0) hi = x;
    newton = x - g / dg;
    if (newton > lo && newton < hi && isfinite(newton) && !(fabs(2.0 * g) > fabs(previous_step * dg)))
      new_x = newton;
    else
      new_x = 0.5 * (lo + hi);
    previous_step = fabs(new_x - x);
    x = new_x;
    evaluated = 0;
    if (hi - lo <= 4.0 * 2.220446049250313e-16 * fmax(1.0, fabs(x))) break;
  }
  if (!evaluated && isometric_eval(p, x, a, lm, &g, &dg, &f)) return -2;
  *lce = x; *force = f; *residual = g;
  return fabs(g) <= fmax(tol, MYOCAL_EQ_ACCEPTED_RESIDUAL) ? (it > max_iter ? max_iter : it) : -1;
}

int myocal_isometric_batch(int n, const double *p, int p_stride, const double *a, const double *lm,
                           double *lce, double *force) {
  int i, failures = 0;
  double residual;
  for (i = 0; i < n; ++i) {
    if (myocal_isometric_equilibrium(p + (long)i * p_stride, a[i], lm[i], MYOCAL_EQ_TOLERANCE,
                                     MYOCAL_EQ_MAX_ITERATIONS, lce + i, force + i, &residual) < 0) ++failures;
  }
  return failures;
}

int myocal_leg8_isometric(const double *p, const double *q, const double *a,
                          double *lce, double *force, double *moment) {
  int m, failures = 0;
  double residual;
  moment[0] = moment[1] = moment[2] = 0.0;
  for (m = 0; m < MYOCAL_N_MUSCLES; ++m) {
    const double *pm = p + m * MYOCAL_N_LEG_MUSCLE_PARAMETERS;
    const double *path = pm + MYOCAL_N_HILL_PARAMETERS;
    const double lm = path[0] - path[1] * q[0] - path[2] * q[1] - path[3] * q[2];
    if (myocal_isometric_equilibrium(pm, a[m], lm, MYOCAL_EQ_TOLERANCE, MYOCAL_EQ_MAX_ITERATIONS,
                                     lce + m, force + m, &residual) < 0) ++failures;
    moment[0] += path[1] * force[m];
    moment[1] += path[2] * force[m];
    moment[2] += path[3] * force[m];
  }
  return failures;
}
