"""The runtime controller (paper §III, eqs. 17-18): :class:`Controller` is the discrete observer-based feedback
that runs at the control period h inside a simulation (``Simulator.run(feedback=ctrl.feedback())``) — observer
update xi+ = A_a xi + B_a u + F (y - y0 - C_a xi) on the augmented ROM (eq. 17) and the offset-free control law
u = u_ref - L (x_hat - x_ref) - B_v^+ (w_hat - w_ref) with saturation to [0, z_max] (eq. 18) — plus its file
format (:meth:`Controller.save`, :func:`load_controller`, the ROM embedded). Its gains come from
:func:`softjax.control.design.synthesize`.
"""

from __future__ import annotations

import dataclasses
from pathlib import Path

import numpy as np

from ..rom import load_rom
from .errors import ControlError

__all__ = ["Controller", "load_controller"]


def scalar_info(info: dict) -> dict:
    """The scalar entries of a synthesis info dict, as ``info_<name>`` file keys."""
    return {f"info_{k}": v for k, v in info.items() if isinstance(v, (int, float, np.floating, np.integer, bool))}


class SampledFeedback:
    """What every runtime controller shares: sampling at its period h inside a simulation, and its file (from
    ``arrays()``). Subclasses provide ``h``, ``control(t, y)`` and ``arrays()``."""

    def feedback(self):
        """Callable for ``Simulator.run(feedback=...)``: samples every h, holds z in between."""

        def fb(t, y):
            if self._z is None or t >= self._next - 1e-9 * self.h:
                self._z = self.control(t, y)
                self._next = t + self.h
            return self._z

        return fb

    def observer_trajectory(self, Z, Y, xi0) -> np.ndarray:
        """The observer's states (K + 1, n) along given samples: xi_0 = xi0, xi_k+1 = observe(xi_k, Z[k], Y[k])
        (Z (K, m) Pa applied, Y (K, p) m measured) — e.g. the reference state of a trajectory the model predicts,
        so that on a plant equal to the model the closed loop follows it with zero feedback."""
        xs = [np.array(xi0, dtype=np.float64).reshape(-1)]
        for z, y in zip(np.asarray(Z, dtype=np.float64), np.asarray(Y, dtype=np.float64)):
            xs.append(self.observe(xs[-1], z, y))
        return np.array(xs)

    def save(self, path) -> Path:
        path = Path(path)
        path.parent.mkdir(parents=True, exist_ok=True)
        np.savez(path, **self.arrays())
        return path


@dataclasses.dataclass(eq=False)
class Controller(SampledFeedback):
    """Discrete observer-based controller (eqs. 17-18) at period h; pressures z = clip(z0 + u, 0, z_max).

    State: xi_hat = (x_r_hat, w_hat). Per sample (marker positions y, (markers, 3), in m):
    u = u_ref - L (x_hat - x_ref) - B_v^+ (w_hat - w_ref); z = clip(z0 + u); xi_hat+ = A_a xi_hat + B_a (z - z0)
    + F (y - y0 - C_a xi_hat). ``reference(t) -> (u_ref, xi_ref)`` with xi_ref = (x_ref, w_ref), usually
    :meth:`steady_state` of the target (default: hold the linearization point)."""

    L: np.ndarray
    F: np.ndarray
    Aa: np.ndarray
    Ba: np.ndarray
    Ca: np.ndarray
    y0: np.ndarray
    z0: np.ndarray
    z_max: np.ndarray
    h: float
    Bv_pinv: np.ndarray
    rom: object = None
    info: dict = dataclasses.field(default_factory=dict)
    disturbance_compensation: bool = False
    P_d: np.ndarray | None = None  # reduced part of the certificate's Lyapunov matrix (physical units)

    def __post_init__(self):
        self.reset()

    @property
    def r(self) -> int:
        return self.L.shape[1]

    def __getstate__(self):  # picklable (stage cache): drop the run-time reference callable and logs
        d = self.__dict__.copy()
        d.update(reference=None, _z=None, _next=0.0, log_t=[], log_z=[], log_xi=[])
        d.pop("_feedforward_cache", None)  # run-time schedules keyed by the model object's id
        return d

    def reset(self, xi0=None, reference=None):
        self.xi = np.zeros(self.Aa.shape[0]) if xi0 is None else np.array(xi0, dtype=np.float64)
        self.reference = reference
        self._next = 0.0
        self._z = None
        self.log_t, self.log_z, self.log_xi = [], [], []

    def law(self, xi, u_ref, xi_ref) -> np.ndarray:
        """The control law of eq. 18 before saturation: u = u_ref - L (x_hat - x_ref) [- B_v^+ (w_hat - w_ref)]."""
        r = self.r
        u = u_ref - self.L @ (xi[:r] - xi_ref[:r])
        if self.disturbance_compensation:
            u = u - self.Bv_pinv @ (xi[r:] - xi_ref[r:])
        return u

    def observe(self, xi, z, y) -> np.ndarray:
        """The observer update of eq. 17 for applied pressures z (Pa) and measured marker positions y (m)."""
        yt = np.asarray(y, dtype=np.float64).reshape(-1) - self.y0
        return self.Aa @ xi + self.Ba @ (z - self.z0) + self.F @ (yt - self.Ca @ xi)

    def control(self, t, y):
        """One sample: returns the pressures z (Pa) and updates the observer."""
        if self.reference is not None:
            u_ref, xi_ref = self.reference(t)
        else:
            u_ref, xi_ref = np.zeros(len(self.z0)), np.zeros(self.Aa.shape[0])
        z = np.clip(self.z0 + self.law(self.xi, u_ref, xi_ref), 0.0, self.z_max)
        self.xi = self.observe(self.xi, z, y)
        self.log_t.append(float(t))
        self.log_z.append(z)
        self.log_xi.append(self.xi.copy())
        return z

    def steady_state(self, u, y):
        """Observer fixed point xi* for constant input u (= z - z0, Pa) and measured marker positions y (m):
        (I - A_a + F C_a) xi* = B_a u + F (y - y0). Used as reference: a plant equilibrium (u, y) is then an
        exact equilibrium of plant + observer + controller (u = u_ref at xi = xi*)."""
        na = self.Aa.shape[0]
        yt = np.asarray(y, dtype=np.float64).reshape(-1) - self.y0
        return np.linalg.solve(np.eye(na) - self.Aa + self.F @ self.Ca, self.Ba @ np.asarray(u) + self.F @ yt)

    def reference_trajectory(self, times, U, Y) -> np.ndarray:
        """Reference states along a slowly varying (quasi-static) trajectory: the observer's fixed point at each
        sample's (u = z - z0, markers y) with the ROM velocity part replaced by the time derivative of its
        displacement part. ``U`` (T, m) Pa, ``Y`` (T, p) m; returns (T, n_a)."""
        Xs = np.array([self.steady_state(u, y) for u, y in zip(U, Y)])
        k = self.rom.k
        Xs[:, :k] = np.gradient(Xs[:, k:2 * k], np.asarray(times, dtype=np.float64), axis=0)
        return Xs

    def dynamic_feedforward(self, times, targets, *, static_gain=None, axes=(0, 1), reg: float = 1e-4,
                            smooth: float = 0.0, exact: bool = False):
        """Feedforward of tip targets (T, 3) m on the uniform grid ``times``: the bounded inverse dynamics of this
        controller's ROM with the static correction from ``static_gain`` (the full-order C_d K^-1 H^T, (p, m) m/Pa)
        (:func:`~softjax.control.feedforward.inverse_dynamics`, its ``exact`` option), tracking the tip on ``axes``.
        Returns (Z (T, m) Pa,
        Y (T, p) m the model's predicted markers, info)."""
        from ..robot import tip_marker
        from .feedforward import inverse_dynamics

        if self.rom is None:
            raise ControlError("dynamic feedforward: the controller has no ROM")
        names = list(self.rom.marker_names)
        row = names.index(tip_marker(names))
        targets = np.atleast_2d(np.asarray(targets, dtype=np.float64))
        scale = None  # as inverse statics: the largest tip displacement (x, y or z) of one cavity at max_pressure
        if static_gain is not None:
            scale = float(np.max(np.abs(np.asarray(static_gain)[3 * row:3 * row + 3] * self.z_max[None, :])))
        Z, info = inverse_dynamics(self.rom, times, targets[:, list(axes)], z_max=self.z_max,
                                   rows=[3 * row + a for a in axes], static_gain=static_gain, reg=reg, smooth=smooth,
                                   exact=exact, scale=scale)
        return Z, info.pop("Y"), info

    def arrays(self) -> dict:
        """The controller file's arrays (:meth:`save`)."""
        arrays = dict(L=self.L, F=self.F, Aa=self.Aa, Ba=self.Ba, Ca=self.Ca, y0=self.y0, z0=self.z0,
                      z_max=self.z_max, h=self.h, Bv_pinv=self.Bv_pinv,
                      disturbance_compensation=self.disturbance_compensation)
        if self.P_d is not None:
            arrays["P_d"] = self.P_d
        arrays.update(scalar_info(self.info))
        if self.rom is not None:
            for k, v in self.rom.arrays().items():
                arrays[f"rom_{k}"] = v
        return arrays

def _controller_from(raw: dict, path) -> Controller:
    missing = [k for k in ("L", "F", "Aa", "Ba", "Ca", "y0", "z0", "z_max", "h") if k not in raw]
    if missing:
        raise ControlError(f"{path}: not a softjax controller file (missing {', '.join(missing)})")
    rom = None
    if "rom_A" in raw:
        import tempfile

        with tempfile.TemporaryDirectory() as d:
            p = Path(d) / "rom.npz"
            np.savez(p, **{k[4:]: v for k, v in raw.items() if k.startswith("rom_")})
            rom = load_rom(p)
    info = {k[5:]: v.item() for k, v in raw.items() if k.startswith("info_")}
    return Controller(L=raw["L"], F=raw["F"], Aa=raw["Aa"], Ba=raw["Ba"], Ca=raw["Ca"], y0=raw["y0"],
                      z0=raw["z0"], z_max=raw["z_max"], h=float(raw["h"]), Bv_pinv=raw["Bv_pinv"], rom=rom,
                      info=info, disturbance_compensation=bool(raw.get("disturbance_compensation", False)),
                      P_d=raw.get("P_d"))


def load_controller(path):
    """Read a controller written by :meth:`Controller.save` (``softjax synthesize``): a :class:`Controller`, or a
    :class:`~softjax.control.scheduled.ScheduledController` for a file written with ``--schedule-points``."""
    path = Path(path)
    if not path.exists():
        raise ControlError(f"{path}: controller file not found")
    try:
        with np.load(path, allow_pickle=False) as f:
            raw = {k: f[k] for k in f.files}
    except (OSError, ValueError) as e:
        raise ControlError(f"{path}: not a controller file ({e})") from None
    if "scheduled_points" in raw:
        from .scheduled import ScheduledController

        n = int(raw["scheduled_points"])
        pts = [_controller_from({k[len(f"p{i}_"):]: v for k, v in raw.items() if k.startswith(f"p{i}_")},
                                f"{path} (point {i})") for i in range(n)]
        info = {k[5:]: v.item() for k, v in raw.items() if k.startswith("info_")}
        return ScheduledController(points=pts, tips=raw["tips"], tip_row=int(raw["tip_row"]),
                                   power=float(raw["power"]), axes=tuple(int(a) for a in raw["axes"]),
                                   gains=raw.get("gains"), info=info)
    return _controller_from(raw, path)
