"""Linear, bilinear and quadratic-in-u models with inputs on the pendulum: one-step training error and
re-encoded open-loop MAE under random torques; then the swing-up to theta = 2 rad by MPC with
each class and each prediction (lifted or re-encoded); then the same open-loop errors with the
models fitted over a box that covers where the random torques take the validation states.

    python python/examples/bilinear_pendulum.py

The pairs are the paper's 51,558 QMC pairs over state x input (80,000 raw Halton points);
the validation is 259 trajectories from states of the region past the training indices,
torques uniform in the input box (+-10), independent per step.
"""

import time

import numpy as np

import bkde


def main() -> None:
    pendulum = bkde.System.builtin("pendulum")
    rng = np.random.default_rng(5)
    x0 = bkde.sample(pendulum, 259, start=300_000)
    u = rng.uniform(-10, 10, (259, 10, 1))
    truth = bkde.simulate(pendulum, x0, 10, u)
    print(f"{'dictionary':<14} {'class':<9} {'regressors':>11} {'fit s':>6} {'train MSE':>10}"
          f"  {'MAE@1 theta / theta_dot':>24}  {'MAE@10 theta / theta_dot':>24}")
    for kind, kw, label in [("rbf", {"n_rbf": 100}, "100 RBFs"), ("legendre", {"degree": 12}, "Legendre 12"),
                            ("legendre", {"degree": 16}, "Legendre 16")]:
        for cls in ["linear", "bilinear", "quadratic"]:
            t = time.perf_counter()
            m = bkde.EDMDc(kind, model_class=cls, **kw).fit(system=pendulum, samples=80_000)
            seconds = time.perf_counter() - t
            with np.errstate(all="ignore"):
                err = np.abs(m.predict(x0, u) - truth).mean(axis=0)
            cells = [f"{err[s, 0]:.2e} / {err[s, 1]:.2e}" for s in (1, 10)]
            print(f"{label:<14} {cls:<9} {m.n_observables_:>5} + {m.B.shape[1]:<3} {seconds:6.2f} "
                  f"{m.diagnostics_['train']['state_mse']:10.2e}  {cells[0]:>24}  {cells[1]:>24}")



def swing_up() -> None:
    """The MPC from rest to theta = 2 rad (10 s, |u| <= 10, q = 1, 0.1, r = 1e-2) on 50-RBF
    models of 20,000 raw QMC points: settling in +-1e-2 rad, the error over the last second."""
    pendulum = bkde.System.builtin("pendulum")
    print(f"\n{'class':<9} {'prediction':<10} {'H':>3} {'settles':>8} {'steady error':>13}"
          f" {'QPs/step':>8} {'ms/step':>8}")
    for cls in ["linear", "bilinear", "quadratic"]:
        model = bkde.EDMDc(n_rbf=50, model_class=cls).fit(system=pendulum, samples=20_000)
        for prediction in ["lifted", "reencoded"]:
            for horizon in [5, 20]:
                mpc = bkde.MPC(model, [2.0, 0.0], horizon=horizon, prediction=prediction)
                loop = mpc.closed_loop([0.0, 0.0], 100)
                err = np.abs(loop["states"][:, 0] - 2.0)
                out = np.nonzero(err > 1e-2)[0]
                settle = "never" if len(out) and out[-1] >= 90 else f"{0.1 * (out[-1] + 1 if len(out) else 0):.1f} s"
                print(f"{cls:<9} {prediction:<10} {horizon:>3} {settle:>8} {err[-10:].max():13.1e}"
                      f" {np.mean(loop['qps']):8.2f} {1e3 * np.median(loop['solve_seconds']):8.2f}")


def wide_box() -> None:
    """Torques of +-10 take the validation states out of the paper's region (theta reaches
    -5.4, theta_dot -7.5 within 10 steps): fit over the box theta +-5, theta_dot +-10 instead
    (the pendulum's flow map as a system of one function), 80,000 QMC points."""
    pendulum = bkde.System.builtin("pendulum")
    rng = np.random.default_rng(5)
    x0 = bkde.sample(pendulum, 259, start=300_000)
    u = rng.uniform(-10, 10, (259, 10, 1))
    truth = bkde.simulate(pendulum, x0, 10, u)
    wide = bkde.System.from_function(
        states=["theta", "theta_dot"], bounds=[(-5.0, 5.0), (-10.0, 10.0)], dt=0.1,
        flow_map=lambda x, v: bkde.flow_map(pendulum, x, v), inputs=["torque"],
        input_bounds=[(-10.0, 10.0)], name="pendulum-wide")
    print(f"\n{'box theta +-5, theta_dot +-10':<30} {'fit s':>6} {'train MSE':>10}"
          f"  {'MAE@1 theta / theta_dot':>24}  {'MAE@10 theta / theta_dot':>24}")
    for degree in [12, 16, 20]:
        for cls in ["bilinear", "quadratic"]:
            t = time.perf_counter()
            m = bkde.EDMDc("legendre", degree=degree, model_class=cls).fit(system=wide, samples=80_000)
            seconds = time.perf_counter() - t
            with np.errstate(all="ignore"):
                err = np.abs(m.predict(x0, u) - truth).mean(axis=0)
            cells = [f"{err[s, 0]:.2e} / {err[s, 1]:.2e}" for s in (1, 10)]
            print(f"{'Legendre ' + str(degree) + ' ' + cls:<30} {seconds:6.2f} "
                  f"{m.diagnostics_['train']['state_mse']:10.2e}  {cells[0]:>24}  {cells[1]:>24}")


if __name__ == "__main__":
    main()
    swing_up()
    wide_box()
