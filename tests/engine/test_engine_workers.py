"""Single-threaded workers (:mod:`cvptools.engine.workers`): one OpenMP thread each, the
caller's modes carried over, errors raised, and the feature tiles they compute equal to the
plain module's features."""

from __future__ import annotations

import threading

import pytest
import torch

from cvptools.engine import FastEngine
from cvptools.engine import workers as wk
from cvptools.layers import FeatureNet

needs_workers = pytest.mark.skipif(not wk.worker_support()[0],
                                   reason=f"no single-threaded workers: {wk.worker_support()[1]}")


@needs_workers
def test_each_worker_runs_one_thread_and_the_caller_keeps_its_own():
    before = torch.get_num_threads()
    caller = threading.get_ident()
    with wk.SingleThreadWorkers(2) as workers:
        got = workers.map(lambda i: (i, torch.get_num_threads(), threading.get_ident()),
                          range(6))
    assert [g[0] for g in got] == list(range(6))  # results in item order
    assert {g[1] for g in got} == {1}
    assert caller not in {g[2] for g in got}
    assert torch.get_num_threads() == before
    # a parallel operator in a worker runs on one thread: the same result as the caller's
    x = torch.rand(300, 400)
    with wk.SingleThreadWorkers(2) as workers:
        assert torch.equal(workers.map(lambda t: t.exp().sum(0), [x])[0], x.exp().sum(0))


@needs_workers
def test_workers_carry_the_callers_grad_inference_and_autocast_modes():
    def modes(_):
        return (torch.is_grad_enabled(), torch.is_inference_mode_enabled(),
                torch.is_autocast_enabled("cpu"), torch.get_autocast_dtype("cpu"))

    with wk.SingleThreadWorkers(2) as workers:
        assert workers.map(modes, [0])[0][:3] == (True, False, False)
        with torch.inference_mode():
            assert workers.map(modes, [0])[0][:3] == (False, True, False)
        with torch.no_grad(), torch.autocast("cpu", dtype=torch.bfloat16):
            assert workers.map(modes, [0])[0] == (False, False, True, torch.bfloat16)


@needs_workers
def test_workers_raise_the_first_error_in_item_order_after_all_calls_ended():
    done = []

    def f(i):
        if i in (1, 3):
            raise KeyError(i)
        done.append(i)
        return i

    with wk.SingleThreadWorkers(2) as workers:
        with pytest.raises(KeyError, match="1"):
            workers.map(f, range(5))
    assert sorted(done) == [0, 2, 4]


@needs_workers
@pytest.mark.parametrize("tile", [None, 3 * 40 * 52, 40 * 52 // 2, 600])
def test_feature_tiles_on_workers_match_the_plain_module_and_the_serial_tiles(tile):
    torch.manual_seed(0)
    net = FeatureNet().eval()
    x = torch.rand(3, 3, 40, 52)
    with torch.no_grad():
        want = net(x)
        serial = FastEngine(tile_pixels=tile, workers=None).features(net, x)
        got = FastEngine(tile_pixels=tile, workers=2).features(net, x)
    torch.testing.assert_close(got, want, rtol=0, atol=1e-5 * float(want.abs().max()))
    torch.testing.assert_close(got, serial, rtol=0, atol=1e-6 * float(want.abs().max()))


def test_resolve_workers_follows_the_callers_threads_and_checks_its_argument(monkeypatch):
    before = torch.get_num_threads()
    supported = wk.worker_support()[0]
    try:
        torch.set_num_threads(2)
        assert wk.resolve_workers("auto") == (2 if supported else 0)
        torch.set_num_threads(1)
        assert wk.resolve_workers("auto") == 0  # one thread: nothing to share out
    finally:
        torch.set_num_threads(before)
    assert wk.resolve_workers(None) == wk.resolve_workers(0) == 0
    for bad in (1, -2, 2.5, "two", True):
        with pytest.raises(ValueError, match="workers"):
            wk.resolve_workers(bad)
        with pytest.raises(ValueError, match="workers"):
            FastEngine(workers=bad)
    monkeypatch.setattr(wk, "_openmp_runtime", lambda: (None, "no OpenMP here"))
    assert wk.worker_support() == (False, "no OpenMP here")
    assert wk.resolve_workers("auto") == 0  # auto falls back to the calling thread
    with pytest.raises(RuntimeError, match="workers=2 cannot run here: no OpenMP here"):
        wk.resolve_workers(2)
    with pytest.raises(RuntimeError, match="no OpenMP here"):
        wk.SingleThreadWorkers(2)
    net = FeatureNet(channels=(4, 4)).eval()
    with torch.no_grad(), pytest.raises(RuntimeError, match="workers=2"):
        FastEngine(workers=2).features(net, torch.rand(1, 3, 8, 8))
    with torch.no_grad():  # the default runs without workers there
        FastEngine().features(net, torch.rand(1, 3, 8, 8))
