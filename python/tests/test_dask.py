"""Sharded EDMD on a Dask LocalCluster of two worker processes: the merged model is the
one-process fit's, the merge tree's result does not depend on the cluster (a worker killed
mid-run changes nothing), and bad shards are refused."""

import os
import pickle
import signal

import numpy as np
import pytest

if os.environ.get("BKDE_REQUIRE_DASK"):
    import distributed  # noqa: F401  (CI installs it: a missing Dask fails there)
else:
    pytest.importorskip("distributed")

from distributed import Client, LocalCluster, wait  # noqa: E402

import bkde  # noqa: E402
import bkde.dask  # noqa: E402
from bkde import _bkde  # noqa: E402

# 12 RBFs at 2x spacing: a well-conditioned solve, so A follows the factor's rounding.
PARAMS = dict(n_rbf=12, width_factor=2.0, device="cpu")


@pytest.fixture(scope="module")
def client():
    cluster = LocalCluster(n_workers=2, threads_per_worker=1, processes=True,
                           dashboard_address=None, silence_logs=40)
    c = Client(cluster)
    yield c
    c.close()
    cluster.close()


def pendulum():
    return bkde.System.builtin("pendulum")


def local_shards(count, samples):
    params = bkde.EDMD(**PARAMS)._native_params(pendulum())
    return [bkde.dask.shard_factor(pendulum(), params, k, count, samples, 0) for k in range(count)]


def values(factor: bytes) -> bytes:
    """A factor file's values and their hash: what follows its JSON header."""
    header = int.from_bytes(factor[8:16], "little")
    return factor[16 + header:]


def test_a_system_pickles_and_one_of_functions_says_how_to_send_it():
    s = pickle.loads(pickle.dumps(bkde.System.builtin("pendulum", damping=0.2)))
    assert s.name == "pendulum" and s.params()["b"] == 0.2
    f = bkde.System.from_function(states=["x"], bounds=[(-1, 1)], dt=0.1,
                                  flow_map=lambda x: 0.5 * x)
    with pytest.raises(TypeError, match="a function that builds it"):
        pickle.dumps(f)


def test_sharded_fit_on_the_cluster_is_the_one_process_fit(client):
    samples = 12_000
    one = bkde.EDMD(**PARAMS).fit(system=pendulum(), samples=samples)
    est = bkde.dask.fit_edmd(client, pendulum(), bkde.EDMD(**PARAMS), shards=5, samples=samples)
    assert est.n_samples_ == one.n_samples_
    d = np.abs(est.A - one.A).max() / np.abs(one.A).max()
    assert d <= 1e-12, d
    info = est.shards_
    assert (info["first"], info["last"], info["shards"]) == (0, 5, 5)
    assert [p["shard"] for p in info["pieces"]] == list(range(5))
    assert sum(p["rows"] for p in info["pieces"]) == one.n_samples_
    # The cluster's tree gives the bytes the same tree gives in this process.
    merged = _bkde.merge_factors(local_shards(5, samples))
    local = _bkde.fit_edmd(pendulum(), None, None, samples=samples, raw=True,
                           factors=[merged], **bkde.EDMD(**PARAMS)._native_params(pendulum()))
    np.testing.assert_array_equal(est.A, local.A)


def test_a_worker_killed_mid_run_does_not_change_the_result(client):
    samples, shards = 800_000, 8
    reference = _bkde.merge_factors(local_shards(shards, samples))
    root, futures = bkde.dask.submit_edmd(client, pendulum(), bkde.EDMD(**PARAMS),
                                          shards=shards, samples=samples)
    done, _ = wait(futures, return_when="FIRST_COMPLETED")
    # Mid-run: a shard is done, the merged factor is not.
    assert not root.done()
    holder = next(iter(client.who_has(list(done)).values()))[0]
    pid = client.run(os.getpid, workers=[holder])[holder]
    os.kill(pid, signal.SIGKILL)
    merged = root.result(timeout=300)
    # The same values bit for bit (the headers differ only in the shards' seconds).
    assert values(merged) == values(reference), "the merged factor differs after a lost worker"
    assert _bkde.factor_info(merged)["rows"] == _bkde.factor_info(reference)["rows"]
    # The nanny restarted the worker: the cluster has two again.
    client.wait_for_workers(2, timeout=120)


def test_factors_of_another_run_or_missing_shards_are_refused():
    a = local_shards(3, 6_000)
    with pytest.raises(ValueError, match="shard 2 of 3 missing"):
        _bkde.merge_factors([a[0], a[2]])
    params = bkde.EDMD(n_rbf=13, width_factor=2.0)._native_params(pendulum())
    other = bkde.dask.shard_factor(pendulum(), params, 1, 3, 6_000, 0)
    with pytest.raises(ValueError, match="dictionary"):
        _bkde.merge_factors([a[0], other])
    with pytest.raises(ValueError, match="shard 3 missing"):
        _bkde.fit_edmd(pendulum(), None, None, samples=6_000, factors=[a[0], a[1]],
                       **bkde.EDMD(**PARAMS)._native_params(pendulum()))
    with pytest.raises(ValueError, match="not a bkde factor file"):
        _bkde.merge_factors([a[0][:100]])
    assert _bkde.merge_plan(3) == ((0, 1), 2)


def damped_rotation():
    """A system of Python functions (a damped rotation, linear: exact in a polynomial
    dictionary), built on whichever process calls it."""
    c, s = 0.98 * np.cos(0.1), 0.98 * np.sin(0.1)
    return bkde.System.from_function(
        states=["x", "y"], bounds=[(-1, 1), (-1, 1)], dt=0.1,
        flow_map=lambda x: np.stack([c * x[:, 0] - s * x[:, 1], s * x[:, 0] + c * x[:, 1]], axis=1))


def test_a_system_of_python_functions_goes_to_the_workers_as_its_builder(client):
    est = bkde.EDMD(dictionary="legendre", degree=2, device="cpu")
    one = bkde.EDMD(dictionary="legendre", degree=2, device="cpu").fit(system=damped_rotation(),
                                                                       samples=4_000)
    sharded = bkde.dask.fit_edmd(client, damped_rotation, est, shards=3, samples=4_000)
    np.testing.assert_allclose(sharded.A, one.A, rtol=0, atol=1e-12)
    with pytest.raises(TypeError, match="a function that builds it"):
        bkde.dask.fit_edmd(client, damped_rotation(), bkde.EDMD(), shards=2, samples=4_000)
