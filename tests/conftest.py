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
