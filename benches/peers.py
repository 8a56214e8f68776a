"""bkde's EDMD beside PyKoopman's and pykoop's with the same RBF dictionary on the same
pairs, in one run: fit time and re-encoded MAE at steps 1, 10 and 100.

The pairs are the paper's pendulum set (Halton indices 0..80000 in the energy region:
51,558 states) stepped by bkde's RK4 flow map; the validation truth is 259 trajectories of
the same flow from random states of the region (bkde's seed), so every library is scored
against the flow it was fitted on. The dictionary is bkde's default, 100 Gaussian RBFs at
the first Halton points of the region, 4x their mean spacing wide in box-normalised
coordinates, with the state: the peers get the data in the coordinates ``x / w`` (w the box
width, no offset, so the state part spans what bkde's does) and the same centres and width,
and the script checks that every library's lift equals bkde's before it fits.

PyKoopman 1.2.1 pins numpy <= 1.26, so this runs in its own environment:

    python -m venv peers && peers/bin/pip install "numpy==1.26.0" "pykoopman==1.2.1" \\
        "pykoop==2.0.1" scipy ./python
    peers/bin/python benches/peers.py [--json out.json]

Each fit is timed as the best of three; the MAE is the mean over trajectories and the two
states (theta, theta_dot) separately.
"""

from __future__ import annotations

import argparse
import json
import time
import importlib.metadata as md
import warnings

import numpy as np

import bkde

STEPS = (1, 10, 100)


def best_of(n, f):
    best, out = float("inf"), None
    for _ in range(n):
        t = time.perf_counter()
        out = f()
        best = min(best, time.perf_counter() - t)
    return best, out


def mae(pred: np.ndarray, truth: np.ndarray) -> dict:
    err = np.mean(np.abs(pred - truth), axis=0)
    return {str(s): [float(v) for v in err[s]] for s in STEPS}


def rollout(step, x0: np.ndarray, steps: int) -> np.ndarray:
    """A re-encoded rollout: a one-step predictor applied to its own output."""
    out = [x0]
    for _ in range(steps):
        out.append(step(out[-1]))
    return np.stack(out, axis=1)


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--json", help="write the results here")
    args = ap.parse_args()

    pendulum = bkde.System.builtin("pendulum")
    x = bkde.sample(pendulum, 80_000, raw=True)
    y = bkde.flow_map(pendulum, x)
    # The validation starts: the CLI's seeded draw is not exposed, so 259 states of the
    # region past the training indices, and their true trajectories.
    x0 = bkde.sample(pendulum, 259, start=1_000_003)
    truth = bkde.simulate(pendulum, x0, max(STEPS))
    lo, hi = np.array(pendulum.bounds).T
    w = hi - lo

    # bkde's dictionary, read back: its centres are the first Halton points of the region,
    # its width is recovered from the lift and then given explicitly to every library.
    centres = bkde.sample(pendulum, 100)
    probe = bkde.EDMD().fit(x, y, system=pendulum)
    z = probe.lift(np.zeros((1, 2)))[0, 2:]
    u0, uc = (0.0 - lo) / w, (centres - lo) / w
    r2 = np.sum((uc - u0) ** 2, axis=1)
    sigma = float(np.median(np.sqrt(-r2 / (2 * np.log(z)))))
    gamma = 0.5 / sigma**2
    rows = []

    def edmd_bkde():
        return bkde.EDMD(centres=centres, width=sigma, rcond=0.0).fit(x, y, system=pendulum)

    seconds, model = best_of(3, edmd_bkde)
    assert np.allclose(model.lift(x[:500]), probe.lift(x[:500]), rtol=0, atol=1e-12)
    rows.append(
        {
            "library": f"bkde {bkde.__version__}",
            "fit": "exact QR, every direction (rcond 0)",
            "fit_s": seconds,
            "mae": mae(model.predict(x0, max(STEPS)), truth),
        }
    )
    seconds, model = best_of(3, lambda: bkde.EDMD(centres=centres, width=sigma).fit(x, y, system=pendulum))
    rows.append(
        {
            "library": f"bkde {bkde.__version__}",
            "fit": f"exact QR, default cut-off (rank {model.diagnostics_['rank']})",
            "fit_s": seconds,
            "mae": mae(model.predict(x0, max(STEPS)), truth),
        }
    )

    # The peers, in the coordinates x / w.
    xs, ys, cs = x / w, y / w, centres / w
    bkde_lift = probe.lift(x[:500])

    try:
        import pykoopman as pk

        def fit_pykoopman():
            obs = pk.observables.RadialBasisFunction(
                rbf_type="gauss", n_centers=100, centers=cs.T, kernel_width=np.sqrt(gamma), include_state=True
            )
            return pk.Koopman(observables=obs, regressor=pk.regression.EDMD(svd_rank=102)).fit(xs, y=ys)

        with warnings.catch_warnings():
            warnings.simplefilter("ignore")
            seconds, m = best_of(3, fit_pykoopman)
            lifted = m.observables.transform(xs[:500])
            assert np.allclose(lifted[:, 2:], bkde_lift[:, 2:], rtol=0, atol=1e-12)
            pred = rollout(lambda s: m.predict(s / w) * w, x0, max(STEPS))

        rows.append(
            {
                "library": f"PyKoopman {md.version('pykoopman')}",
                "fit": "EDMD, SVD keeping all 102 directions",
                "fit_s": seconds,
                "mae": mae(pred, truth),
            }
        )
    except ImportError as e:
        print(f"PyKoopman not installed ({e}): its row is left out")

    try:
        import pykoop

        # Pairs as episodes of two states each.
        n = xs.shape[0]
        ep = np.repeat(np.arange(n), 2)[:, None].astype(float)
        data = np.hstack([ep, np.stack([xs, ys], axis=1).reshape(2 * n, 2)])

        def fit_pykoop():
            kp = pykoop.KoopmanPipeline(
                lifting_functions=[
                    ("rbf", pykoop.RbfLiftingFn(rbf="gaussian", centers=pykoop.DataCenters(centers=cs), shape=np.sqrt(gamma)))
                ],
                regressor=pykoop.Edmd(),
            )
            return kp.fit(data, n_inputs=0, episode_feature=True)

        with warnings.catch_warnings():
            warnings.simplefilter("ignore")
            seconds, kp = best_of(3, fit_pykoop)
            lifted = kp.lift(xs[:500], episode_feature=False)
            assert np.allclose(lifted[:, 2:], bkde_lift[:, 2:], rtol=0, atol=1e-12)
            # predict() reads the episode column the pipeline was fitted with.
            def step(s):
                rows_ = np.hstack([np.arange(len(s), dtype=float)[:, None], s / w])
                return kp.predict(rows_)[:, 1:] * w

            pred = rollout(step, x0, max(STEPS))
        rows.append(
            {
                "library": f"pykoop {md.version('pykoop')}",
                "fit": "EDMD (lstsq)",
                "fit_s": seconds,
                "mae": mae(pred, truth),
            }
        )
    except ImportError as e:
        print(f"pykoop not installed ({e}): its row is left out")

    print(f"pendulum, {x.shape[0]} QMC pairs, 100 RBFs (sigma {sigma:.4g} of the box), 259 trajectories")
    print(f"{'library':<18} {'fit':<44} {'fit s':>7}  " + "  ".join(f"MAE@{s:<3} theta / theta_dot" for s in STEPS))
    for r in rows:
        cells = "  ".join(f"{r['mae'][str(s)][0]:8.2e} / {r['mae'][str(s)][1]:8.2e}" for s in STEPS)
        print(f"{r['library']:<18} {r['fit']:<44} {r['fit_s']:7.2f}  {cells}")
    if args.json:
        with open(args.json, "w") as f:
            json.dump({"sigma": sigma, "rows": rows}, f, indent=2)


if __name__ == "__main__":
    main()
