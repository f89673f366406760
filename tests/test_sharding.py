"""Scale-out: a batch sharded over two (forced) CPU devices equals the single-device result."""

import json
import os
import subprocess
import sys
import textwrap

import jax.numpy as jnp
import numpy as np

from jaxpen import SandParams, soil
from jaxpen.sharding import sharded_vmap

SCRIPT = textwrap.dedent("""
    import json, jax
    jax.config.update("jax_enable_x64", True)
    import jax.numpy as jnp
    from jaxpen import SandParams, soil
    from jaxpen.sharding import sharded_vmap
    assert len(jax.devices()) == 2, jax.devices()
    f = lambda rho, q: soil.pressure(rho, 2300.0, q)
    rho = jnp.linspace(1800.0, 2290.0, 7)  # odd: exercises the padding
    out = sharded_vmap(f, in_axes=(0, None))(rho, SandParams())
    even = sharded_vmap(f, in_axes=(0, None))(jnp.linspace(1800.0, 2290.0, 8), SandParams())
    import jaxpen
    from jaxpen import problems, signals
    cfg = problems.inverse_experiment("flat", cells_per_radius=3, duration=10e-6)
    peak = sharded_vmap(lambda v: signals.peak_force(jaxpen.simulate(cfg, velocity=v)))(
        jnp.array([150.0, 200.0, 276.0]))
    print(json.dumps({"out": [float(x) for x in out], "peak": [float(x) for x in peak],
                      "shards": len(even.sharding.device_set)}))
""")


def test_sharded_equals_single_device():
    # the suite's XLA flags (conftest.py: the cheap optimisation level) plus two host devices
    flags = os.environ.get("XLA_FLAGS", "") + " --xla_force_host_platform_device_count=2"
    env = dict(os.environ, XLA_FLAGS=flags.strip(), JAX_PLATFORMS="cpu")
    proc = subprocess.run([sys.executable, "-c", SCRIPT], capture_output=True, text=True,
                          env=env, timeout=300)
    assert proc.returncode == 0, proc.stderr
    got = json.loads(proc.stdout.strip().splitlines()[-1])
    rho = jnp.linspace(1800.0, 2290.0, 7)
    ref = soil.pressure(rho, 2300.0, SandParams())
    np.testing.assert_allclose(got["out"], np.asarray(ref), rtol=1e-14)
    assert got["shards"] == 2  # the batch really was laid over both devices
    # a sharded velocity sweep of the solver equals the single-device runs
    import jaxpen
    from jaxpen import problems, signals
    cfg = problems.inverse_experiment("flat", cells_per_radius=3, duration=10e-6)
    single = [float(signals.peak_force(jaxpen.simulate(cfg, velocity=v))) for v in (150.0, 200.0, 276.0)]
    np.testing.assert_allclose(got["peak"], single, rtol=1e-10)


def test_sharded_vmap_single_device_and_errors():
    f = lambda rho, q: soil.loading_pressure(rho, q)
    rho = jnp.linspace(1800.0, 2200.0, 5)
    np.testing.assert_allclose(sharded_vmap(f, in_axes=(0, None))(rho, SandParams()),
                               soil.loading_pressure(rho, SandParams()), rtol=1e-14)
    import pytest
    with pytest.raises(ValueError, match="leading size"):
        sharded_vmap(lambda a, b: a + b, in_axes=(0, 0))(jnp.ones(3), jnp.ones(4))
