"""Energy sub-optimal SMC: one steepest-descent step on the Hamiltonian (paper §3.2, Eq. 20-26; docs/control.md)."""

from __future__ import annotations

import dataclasses

import jax

from .._jax import jnp
from ..model import _components as C
from ..model._components import comps
from ..model.ops import matvec
from ..model.plant import nominal_derivative
from ..model.vehicle import Vehicle
from .protocol import Context, Output
from .smc import SMC, smc_force


@dataclasses.dataclass(frozen=True)
class SOSMC:
    """SOSMC on the free DOFs: the SMC ``smc`` plus the step ``delta`` (m) of Eq. 26 and the cost weights
    ``Q`` (2n x 2n), ``U`` (m x m) of Eq. 20 (a pytree; gains batchable with vmap).

    The costate P of Eq. 24 is obtained by the static ``costate`` mode (docs/control.md):

    - ``windowed``: P is the controller's state, integrated forward beside the plant from 0 and
      reset to 0 every ``window`` seconds;
    - ``receding``: P(t) from P(t + ``horizon``) = 0 on a prediction of the nominal closed loop
      under SMC at ``prediction_dt`` (the loop's own step, ``Context.predict``);
    - ``none``: P = 0, so f = (I - delta U) f_SMC.
    """

    smc: SMC
    delta: jax.Array
    Q: jax.Array
    U: jax.Array
    costate: str = dataclasses.field(default="windowed", metadata=dict(static=True))
    window: float = dataclasses.field(default=1.0, metadata=dict(static=True))
    horizon: float = dataclasses.field(default=2.0, metadata=dict(static=True))
    prediction_dt: float = dataclasses.field(default=0.1, metadata=dict(static=True))

    kind = "sosmc"
    GAINS = SMC.GAINS + ("delta", "Q", "U")

    # the SMC's gains, read through
    S1 = property(lambda self: self.smc.S1)
    S2 = property(lambda self: self.smc.S2)
    lam = property(lambda self: self.smc.lam)
    gamma = property(lambda self: self.smc.gamma)
    A = property(lambda self: self.smc.A)
    K = property(lambda self: self.smc.K)
    Minv = property(lambda self: self.smc.Minv)
    surface = property(lambda self: self.smc.surface)

    def replace(self, **changes) -> "SOSMC":
        """A copy with some fields changed; the SMC's own fields (lam, S1, A, ...) are passed to ``smc``."""
        inner = {k: changes.pop(k) for k in list(changes) if k in _SMC_FIELDS}
        if inner:
            changes["smc"] = changes.get("smc", self.smc).replace(**inner)
        return dataclasses.replace(self, **changes)

    # -- the controller protocol (sosmc.control.protocol)
    @property
    def lookahead(self):
        return (prediction_steps(self), self.prediction_dt) if self.costate == "receding" else None

    @property
    def has_rate(self) -> bool:
        return self.costate == "windowed"

    def init(self, veh, x0):
        return jnp.zeros_like(x0) if self.costate == "windowed" else ()

    def output(self, veh, ctx: Context, x, state) -> Output:
        parts = smc_force(veh, self.smc, x, ctx.rp, ctx.current)
        if self.costate == "windowed":
            P = state
        elif self.costate == "receding":
            P = receding_costate(veh, self, x, ctx)
        else:
            P = jnp.zeros_like(x)
        f = sosmc_force(parts.f, hamiltonian_gradient(veh, self, parts.f, P), self.delta)
        return Output(f, parts.f1, parts.f2, parts.f3, parts.sigma, P)

    def rate(self, veh, x, state, x_d):
        return costate_rhs(veh, self, x, x_d, state) if self.costate == "windowed" else None

    def update(self, veh, state, k, dt):
        """The windowed costate restarts from 0 at every multiple of the window (k steps done). A window of more
        steps than any run has (``WINDOW_STEPS``) never restarts it, however long: its step count as an integer of
        the program would overflow."""
        if self.costate != "windowed":
            return state
        steps = self.window / dt
        w_steps = max(1, int(round(steps))) if steps < WINDOW_STEPS else WINDOW_STEPS
        return jnp.where(k % w_steps == 0, jnp.zeros_like(state), state)


#: more steps than a run may have (sosmc.sim.loop.MAX_STEPS, 1e9), within int32
WINDOW_STEPS = 2**31 - 1


_SMC_FIELDS = {f.name for f in dataclasses.fields(SMC)}
jax.tree_util.register_dataclass(SOSMC, data_fields=["smc", "delta", "Q", "U"],
                                 meta_fields=["costate", "window", "horizon", "prediction_dt"])


def hamiltonian(veh: Vehicle, ctrl: SOSMC, x, f, P, x_d):
    """H = 1/2 f'Uf + 1/2 (x - x_d)'Q(x - x_d) + P' F(x, f), F with the smoothed drag D_mod (Eq. 22)."""
    e = x - x_d
    return 0.5 * f @ ctrl.U @ f + 0.5 * e @ ctrl.Q @ e + P @ nominal_derivative(veh, x, f, smooth=True)


def hamiltonian_gradient(veh: Vehicle, ctrl: SOSMC, f, P):
    """dH/df = U f + B' M^-T P1 (Eq. 25); ``ctrl`` must be prepared (its SMC holds M_r^-1)."""
    n = veh.n_free
    return matvec(ctrl.U, f) + matvec(veh.B_r.T, matvec(ctrl.Minv.T, P[:n]))


def costate_rhs(veh: Vehicle, ctrl: SOSMC, x, x_d, P):
    """P' = -dH/dx = -Q (x - x_d) - (dF/dx)' P with f held fixed (Eq. 24); (dF/dx)' P by reverse-mode AD.

    F is affine in f with a constant input matrix, so dF/dx does not depend on f. F is differentiated with
    respect to the state's components, taken apart before the AD: differentiated with respect to the array,
    the transpose of every component's slice is an array padded with zeros, and those are summed, which costs
    a batched XLA loop about a quarter of its time (BENCHMARKS.md, eleventh round). The arithmetic is the same.
    The rate is formed component by component and stacked once.
    """
    f0 = jnp.zeros(veh.B.shape[1])
    xs = comps(x)
    _, vjp = jax.vjp(lambda c: nominal_derivative(veh, c, f0, smooth=True), xs)
    Qe = C.mv(ctrl.Q, C.vsub(xs, comps(x_d)))
    return C.stack([C.sub(C.neg(q), a) for q, a in zip(Qe, vjp(P)[0])], x[0])


def sosmc_force(f_smc, grad, delta):
    """f_SOSMC = f_SMC - delta (.) dH/df (Eq. 26)."""
    return f_smc - delta * grad


def prediction_steps(ctrl: SOSMC) -> int:
    """K = T_h / prediction_dt, the number of prediction steps of the receding costate."""
    return max(1, int(round(ctrl.horizon / ctrl.prediction_dt)))


def receding_costate(veh: Vehicle, ctrl: SOSMC, x, ctx: Context):
    """P(t) from the boundary condition P(t + T_h) = 0 (docs/control.md, ``receding``).

    The loop predicts the nominal closed loop under SMC over [t, t + T_h] at ``prediction_dt``
    (``ctx.predict``, its own RK4 step); the costate equation (Eq. 24) is then integrated
    backward from P(t + T_h) = 0 with Heun's method on the predicted grid.
    """
    hp = ctrl.prediction_dt
    ys, xds = ctx.predict(ctrl.smc, x, prediction_steps(ctrl), hp, ctx.ahead)

    def backward(P, k):
        # dP/d(-t) = -P' : step from node k+1 back to node k
        g1 = -costate_rhs(veh, ctrl, ys[k + 1], xds[k + 1], P)
        g0 = -costate_rhs(veh, ctrl, ys[k], xds[k], P + hp * g1)
        return P + 0.5 * hp * (g1 + g0), None

    P0, _ = jax.lax.scan(backward, jnp.zeros_like(x), jnp.arange(ys.shape[0] - 2, -1, -1))
    return P0
