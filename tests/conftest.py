"""Shared test options.

``--device`` picks the Warp device that every device-generic test runs on::

    python -m pytest --device cuda:0          # the device-parametrised tests on the first GPU
    python -m pytest                          # cpu (the default)
    LBMDEM_TEST_DEVICE=cuda:0 python -m pytest  # the same as --device cuda:0 (older spelling)

The option wins over the environment variable.  The chosen device is also made Warp's default
device for the session, so product calls that leave ``device`` out follow the flag too.

Tests take the device from the ``device`` fixture.  A test that only means something on a GPU is
marked ``@pytest.mark.cuda`` and is skipped, with the reason, when the device is the CPU.
"""

import os

import pytest

ENV_VAR = "LBMDEM_TEST_DEVICE"


def pytest_addoption(parser):
    parser.addoption("--device", action="store", default=None, metavar="DEVICE",
                     help=f"Warp device for the device-generic tests: cpu (default) or cuda:N; "
                          f"falls back to ${ENV_VAR}")


def _requested_device(config) -> str:
    return config.getoption("--device") or os.environ.get(ENV_VAR) or "cpu"


def pytest_configure(config):
    config.addinivalue_line("markers", "cuda: only meaningful on a CUDA device; skipped on the CPU")
    name = _requested_device(config)
    import warp as wp

    wp.config.quiet = True
    wp.init()
    try:
        dev = wp.get_device(name)
    except Exception as exc:  # an unknown name or a GPU that is not there: stop before any test runs
        raise pytest.UsageError(f"--device {name!r}: Warp has no such device ({exc})") from exc
    wp.set_device(dev)
    config._lbmdem_device = str(dev.alias)


def pytest_report_header(config):
    return f"lbmdem test device: {config._lbmdem_device}"


def pytest_collection_modifyitems(config, items):
    if config._lbmdem_device.startswith("cuda"):
        return
    skip = pytest.mark.skip(reason=f"needs a CUDA device (run with --device cuda:0); the test device is "
                                   f"{config._lbmdem_device}")
    for item in items:
        if item.get_closest_marker("cuda") is not None:
            item.add_marker(skip)


@pytest.fixture(scope="session")
def device(pytestconfig) -> str:
    """The Warp device name the device-generic tests run on ("cpu" or "cuda:N")."""
    return pytestconfig._lbmdem_device


@pytest.fixture(scope="session")
def on_cpu(device) -> bool:
    """True on the CPU, where Warp's kernels run in a fixed order: results are bit-identical there."""
    return device == "cpu"


EPS = {"fp16": 2.0**-10, "fp32": 2.0**-23, "fp64": 2.0**-52}


def reorder_tolerance(precision, steps, terms):
    """Relative tolerance (of a field's largest magnitude) between two runs of the same arithmetic in another
    order: a CUDA atomic sum, or two kernels that nvcc contracts into fused multiply-adds differently.  One
    reordered (or contracted) sum of ``terms`` terms differs by at most about ``terms`` ulps of its largest
    term; each of ``steps`` steps adds at most that to a cell and the BGK/TRT step does not amplify it
    (tau > 1/2): steps · terms · eps of the compute precision (fp32 for fp16 storage), plus four fp16 ulps
    where a changed fp32 value tips fp16's stochastic rounding to the neighbouring value."""
    tol = steps * terms * EPS["fp64" if precision == "fp64" else "fp32"]
    return tol + (4.0 * EPS["fp16"] if precision == "fp16" else 0.0)


def assert_same_or_close(a, b, on_cpu, tol, what=""):
    """Bit for bit on the CPU (one thread at a time: the same order); on a GPU within ``tol`` of b's largest
    magnitude (:func:`reorder_tolerance`)."""
    import numpy as np

    a, b = np.asarray(a), np.asarray(b)
    if on_cpu:
        np.testing.assert_array_equal(a, b, err_msg=what)
    else:
        scale = float(np.max(np.abs(b))) if b.size else 0.0
        np.testing.assert_allclose(a.astype(np.float64), b.astype(np.float64), rtol=0.0, atol=tol * scale,
                                   err_msg=what)


@pytest.fixture(scope="session", autouse=True)
def shared_scene_packings(tmp_path_factory):
    """A scene's generated bed, deposited once per test session and shared by every run that asks for the same one.

    A generated bed is a pure function of what ``simulation._scene_packing`` hands to ``deposition.pack``: the CPU's
    DEM adds the contact forces in a fixed order, so the same arguments give the same grains bit for bit
    (tests/test_same_bed.py::test_the_cpu_deposition_is_deterministic checks that on fresh depositions).  Many
    tests run the default scene's first packings (about 30 s of launch-bound DEM each on the CPU), so the first
    deposition of each argument set is pickled to a folder the xdist workers share and later ones read it back,
    replaying the deposition's log lines.  Only the scene path is cached: ``pack()`` called directly (the
    deposition tests) always deposits, and a test that replaces ``deposition.pack`` (to see that no deposition
    starts) gets its replacement."""
    import hashlib
    import pickle

    from warp_lbmdem import deposition as packing, simulation

    base = tmp_path_factory.getbasetemp()
    folder = (base.parent if os.environ.get("PYTEST_XDIST_WORKER") else base) / "scene_packings"
    folder.mkdir(exist_ok=True)
    real_pack, real_scene_packing = packing.pack, simulation._scene_packing

    def cached_pack(*args, log=None, **kwargs):
        try:
            key = hashlib.sha256(pickle.dumps((args, sorted(kwargs.items())))).hexdigest()
        except Exception:  # (an argument that does not pickle: no caching)
            return real_pack(*args, log=log, **kwargs)
        path = folder / f"{key}.pkl"
        if path.is_file():
            pk, lines = pickle.loads(path.read_bytes())
            for line in lines:
                if log is not None:
                    log(line)
            return pk
        lines = []

        def record(msg):
            lines.append(msg)
            if log is not None:
                log(msg)

        pk = real_pack(*args, log=record, **kwargs)
        tmp = folder / f"{key}.{os.getpid()}.tmp"
        tmp.write_bytes(pickle.dumps((pk, lines)))
        os.replace(tmp, path)  # (atomic: another worker reads a whole file or none)
        return pk

    def scene_packing_once(scene, log=None):
        if packing.pack is not real_pack:  # (replaced by a test: leave its replacement to run)
            return real_scene_packing(scene, log)
        packing.pack = cached_pack
        try:
            return real_scene_packing(scene, log)
        finally:
            packing.pack = real_pack

    simulation._scene_packing = scene_packing_once
    yield folder
    simulation._scene_packing = real_scene_packing
