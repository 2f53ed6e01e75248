"""pendulab: RL controllers for the Quanser IP02 inverted pendulum, and why model fidelity
decides whether they survive the real rig.

Precision policy: importing pendulab enables JAX's float64 (``jax_enable_x64``), because
the physics checks, linearization, sensitivities and LQR need it. Code that wants speed
(batch simulation, training) passes float32 arrays explicitly; JAX keeps float32 when all
inputs are float32. The tests show where float32 gives the same answers.

Dispatch policy: importing pendulab makes JAX's CPU dispatch synchronous
(``jax_cpu_enable_async_dispatch`` off; it takes effect for the CPU client JAX creates
at its first computation, so before that). A compiled call then runs in the calling
thread rather than on a worker thread the caller waits for: the rig loop's calls under a
loaded machine, measured (issue 25, 2 busy loops on 2 cores, the filter and a 4-72-20-1
policy a period, 10,000 periods): p99 3.21 ms and 119 periods over 2 ms asynchronous,
p99 0.38 ms and none (the worst 1.75 ms) synchronous. Training took as long either way
(43.8-46.3 s against 45.8-45.9 s).
``jax.config.update("jax_cpu_enable_async_dispatch", True)`` right after importing
pendulab undoes it.

The main API, in the paper's notation (state ``z = (x, x_dot, alpha, alpha_dot)``, SI
units, ``alpha = 0`` upright, voltage ``V`` in volts):

>>> import numpy as np
>>> import pendulab as pl
>>> A, B = pl.linearize("lab")                  # Jacobians at upright, by AD
>>> A.shape, B.shape
((4, 4), (4, 1))
>>> bool(max(np.linalg.eigvals(A).real) > 0)    # the upright pendulum is unstable
True
>>> dz = pl.lab([0.0, 0.0, 0.1, 0.0], 2.0)      # f(z, V, params) -> dz/dt
>>> [round(float(v), 4) for v in dz]
[0.0, 3.1925, 0.0, 9.4373]
>>> from pendulab import lqr
>>> traj = pl.simulate("lab", lqr.design("lab"), [0, 0, 0.1, 0], 5.0)
>>> traj.z.shape, bool(abs(traj.z[-1, 2]) < 1e-3)   # 501 samples; balanced
((501, 4), True)
>>> pl.Params(B_c=4.3).B_c
4.3

See ``docs/architecture.md`` for the layers and where each paper concept lives.
"""

from __future__ import annotations

import jax

jax.config.update("jax_enable_x64", True)
jax.config.update("jax_cpu_enable_async_dispatch", False)

from pendulab._internal.version import VERSION  # noqa: E402
from pendulab.controllers import Policy, constant, linear, load_controller, mlp, zero  # noqa: E402
from pendulab.errors import PendulabError  # noqa: E402
from pendulab.integrators import rk4, semi_implicit_euler, solve_reference  # noqa: E402
from pendulab.models import (  # noqa: E402
    MODELS,
    Model,
    get_model,
    lab,
    lab_as_printed,
    linearize,
    lti,
    lti_matrices,
    register_model,
    simplified,
)
from pendulab.params import PARAMETERS, Params  # noqa: E402
from pendulab.simulation import Trajectory, control_step, simulate  # noqa: E402

__version__ = VERSION

__all__ = [
    "MODELS", "PARAMETERS", "Model", "Params", "PendulabError", "Policy", "Trajectory",
    "__version__", "constant", "control_step", "get_model", "lab", "lab_as_printed",
    "linear", "linearize", "load_controller", "lti", "lti_matrices", "mlp",
    "register_model", "rk4", "semi_implicit_euler", "simplified", "simulate",
    "solve_reference", "zero",
]


def _register_envs() -> None:
    from pendulab.envs import register_envs

    register_envs()


_register_envs()
