"""The controller protocol: what the one closed loop (:func:`sosmc.sim.loop.closed_loop`) asks of a controller.

A controller is an immutable pytree (its gains can be batched with ``vmap``) with

- ``init(veh, x0) -> state``: its own state at t = 0 (a pytree; ``()`` if it has none);
- ``output(veh, ctx, x, state) -> Output``: the force f and its parts at one instant, given
  the plant state x (free DOFs), its own state and the loop's :class:`Context`;
- ``rate(veh, x, state, x_d) -> state'``: the time derivative of its continuous state,
  integrated by the loop beside the plant's with the same integrator (``None`` when the
  controller has no continuous state);
- optionally ``has_rate``: whether ``rate`` gives a derivative (not ``None``), so that the loop need not
  trace ``rate`` to find out (tests/test_control.py holds each controller's to what its ``rate`` returns);
- ``update(veh, state, k, dt) -> state``: a discrete update after step k (e.g. a reset);
- ``lookahead``: ``(K, h)`` if ``output`` reads the reference at t + j h, j = 0..K
  (``ctx.ahead(j)``), else ``None``;
- optionally ``plan(veh, ctx, x, state) -> state``: called at each control instant before
  ``output`` (e.g. a receding-horizon solve storing its solution, warm start of the next).

The loop knows no controller by name: SMC, SOSMC with each costate mode and the optimum
tracker all go through these five members; the PID too, and the NMPC adds ``plan``.
"""

from __future__ import annotations

from typing import Any, Callable, NamedTuple, Protocol

import jax

from ..model.reference import RefPoint


class Output(NamedTuple):
    """A controller's force and its parts (recorded by the loop; zeros where a part does not apply)."""

    f: jax.Array      # applied generalized force on the inputs (m)
    f1: jax.Array     # feed-forward part (Eq. 17)
    f2: jax.Array     # stabilising part (Eq. 18)
    f3: jax.Array     # switching part (Eq. 19)
    sigma: jax.Array  # sliding variable (Eq. 4), n
    P: jax.Array      # costate used (Eq. 24), 2n


class Context(NamedTuple):
    """What the loop tells a controller at one evaluation.

    ``k`` step index, ``t`` time (``None`` inside a prediction, whose steps are counted from 0),
    ``rp`` the reference at t; ``ahead(j)`` the reference at
    t + j h of the controller's ``lookahead``; ``predict(ctrl, x, steps, h, ahead)`` runs the
    loop's own step on the *nominal* model under ``ctrl`` and returns the states at the
    ``steps + 1`` nodes and the reference x_d there (the receding costate's prediction).
    ``current``: the NED current velocity (3, m/s) when the controller is told it (a scenario's
    ``[current] known = true``, docs/realism.md), else ``None``.
    """

    k: Any
    t: Any
    rp: RefPoint
    ahead: Callable[[int], RefPoint] | None = None
    predict: Callable | None = None
    current: Any = None


class Controller(Protocol):
    lookahead: tuple[int, float] | None

    def init(self, veh, x0): ...

    def output(self, veh, ctx: Context, x, state) -> Output: ...

    def rate(self, veh, x, state, x_d): ...

    def update(self, veh, state, k, dt): ...
