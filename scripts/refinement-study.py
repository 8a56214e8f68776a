#!/usr/bin/env python3
"""What iterative refinement with extended-precision residuals buys the exact solve on
the pendulum's most ill-conditioned dictionaries (cond(Z) > 1e13): 100 Gaussian RBFs at
4x their spacing and the union Legendre 11 + 24 RBFs, RK8 pairs, no cut-off.

Only the state rows of A matter to a re-encoded rollout, so those are compared: bkde's
QR solve, NumPy's SVD least squares, and three refinement steps of the latter with the
residual Y - Z X computed in long double (80-bit on x86-64), each correction solved in
f64. One-step state MSE on the fitting four fifths and the held-out fifth.

    python3 scripts/refinement-study.py      (needs the bkde package and NumPy)
"""
import time

import numpy as np

import bkde


def mse(a_rows, z, y):
    return float(np.mean((z @ a_rows.T - y) ** 2))


def main():
    pendulum = bkde.System.builtin("pendulum")
    x = bkde.sample(pendulum, 80_000, raw=True)
    y = bkde.flow_map(pendulum, x, integrator="rk8")
    hold = np.arange(len(x)) % 5 == 4
    xf, yf, xh, yh = x[~hold], y[~hold], x[hold], y[hold]
    cases = [
        ("100 RBFs at 4x", dict(dictionary="rbf")),
        ("Legendre 11 + 24 RBFs", dict(dictionary="legendre+rbf", degree=11, n_rbf=24)),
    ]
    for name, kw in cases:
        model = bkde.EDMD(rcond=0.0, **kw).fit(xf, yf, system=pendulum)
        z, zh = model.lift(xf), model.lift(xh)
        t = time.time()
        plain = np.linalg.lstsq(z, yf, rcond=0)[0]
        rows = [("bkde QR, rcond 0", model.A[:2].T), ("NumPy lstsq, rcond 0", plain)]
        zl, yl = z.astype(np.longdouble), yf.astype(np.longdouble)
        refined = plain.copy()
        for it in range(3):
            r = (yl - zl @ refined.astype(np.longdouble)).astype(np.float64)
            refined = refined + np.linalg.lstsq(z, r, rcond=0)[0]
            rows.append((f"+ refinement {it + 1} (long-double residual)", refined.copy()))
        print(f"{name}: cond(Z) {np.linalg.cond(z):.2e}, refinement {time.time() - t:.1f} s")
        for label, x_rows in rows:
            a = x_rows.T
            print(f"  {label:44s} fit {mse(a, z, yf):.3e}  held-out {mse(a, zh, yh):.3e}")


if __name__ == "__main__":
    main()
