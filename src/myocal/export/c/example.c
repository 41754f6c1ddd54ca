/* Example: evaluate the eight-muscle leg's state equation and its Jacobian, and
 * solve the isometric equilibrium, from C.  Build with `make`, run with ./example. */
#include <stdio.h>
#include "myocal_model.h"
#include "myocal.h"

int main(void) {
  double x[16], xdot[16], u[8], q[3] = {0.3, 0.5, -0.1};
  double f[16], force[8], moment[3], lce[8], a[8];
  const casadi_real *arg[MYOCAL_LEG_SZ_ARG];
  casadi_real *res[MYOCAL_LEG_SZ_RES];
  casadi_int iw[MYOCAL_LEG_SZ_IW + 1];
  casadi_real w[MYOCAL_LEG_SZ_W + 1];
  int i;
  for (i = 0; i < 8; ++i) {
    x[i] = 0.1 + 0.1 * i;       /* active states */
    x[8 + i] = 0.8 + 0.05 * i;  /* normalised CE lengths */
    xdot[i] = 0.0;
    xdot[8 + i] = -0.5 + 0.15 * i; /* CE velocities, Lceopt/s */
    u[i] = 0.5;
    a[i] = (i % 2 == 0) ? 1.0 : 0.0;
  }
  arg[0] = x; arg[1] = xdot; arg[2] = u; arg[3] = MYOCAL_LEG8_PARAMETERS; arg[4] = q;
  res[0] = f; res[1] = force; res[2] = moment;
  if (myocal_leg8(arg, res, iw, w, 0)) return 1;
  for (i = 0; i < 16; ++i) printf("f[%d] = %.17g\n", i, f[i]);
  for (i = 0; i < 8; ++i) printf("force[%d] = %.17g\n", i, force[i]);
  for (i = 0; i < 3; ++i) printf("moment[%d] = %.17g\n", i, moment[i]);
  if (myocal_leg8_isometric(MYOCAL_LEG8_PARAMETERS, q, a, lce, force, moment) != 0) return 2;
  for (i = 0; i < 8; ++i) printf("equilibrium lce[%d] = %.17g\n", i, lce[i]);
  for (i = 0; i < 3; ++i) printf("equilibrium moment[%d] = %.17g\n", i, moment[i]);
  return 0;
}
