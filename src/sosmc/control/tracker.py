"""The optimum tracker: an open-loop optimum (docs/studies.md) flown on the uncertain plant with SMC on the residual."""

from __future__ import annotations

import dataclasses

import jax

from .._jax import jnp
from ..model.ops import eta_rate
from ..model.plant import nominal_derivative
from ..model.reference import RefPoint
from .protocol import Context, Output
from .smc import SMC, smc_force


@dataclasses.dataclass(frozen=True)
class Tracker:
    """f = f*(t_k) + f_SMC(x; x*) - f_SMC(x*; x*): the SMC of Eq. 16-19 tracking the optimal trajectory x*(t)
    instead of x_d(t), with the optimal force f* as feed-forward (on the nominal plant the feedback is 0).

    ``xs`` (N + 1, 2n) the optimum's states at the loop's steps, ``fs`` (N, m) its force over each step.
    The SMC's reference point at step k is eta*, nu*, eta*' = J(eta*) nu*, nu*' = F_nu(x*, f*).
    """

    smc: SMC
    xs: jax.Array
    fs: jax.Array

    kind = "tracker"
    GAINS = SMC.GAINS
    lookahead = None
    has_rate = False

    def replace(self, **changes) -> "Tracker":
        return dataclasses.replace(self, **changes)

    def init(self, veh, x0):
        return ()

    def output(self, veh, ctx: Context, x, state) -> Output:
        n = veh.n_free
        k = jnp.minimum(ctx.k, self.fs.shape[0] - 1)
        xk, fk = self.xs[k], self.fs[k]
        rp = RefPoint(eta=xk[n:], eta_dot=eta_rate(veh, xk), nu=xk[:n], nu_dot=nominal_derivative(veh, xk, fk)[:n])
        fb, f0 = smc_force(veh, self.smc, x, rp), smc_force(veh, self.smc, xk, rp)
        f = fk + fb.f - f0.f
        return Output(f, fk, fb.f - f0.f, jnp.zeros_like(f), fb.sigma, jnp.zeros_like(x))

    def rate(self, veh, x, state, x_d):
        return None

    def update(self, veh, state, k, dt):
        return state


jax.tree_util.register_dataclass(Tracker, data_fields=["smc", "xs", "fs"], meta_fields=[])
