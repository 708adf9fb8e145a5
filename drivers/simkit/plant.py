"""The simulated MEHA plant: the model (model/) advanced on the rig clock, the thing the simulated
instruments drive and read.

The generator and the amplifier set its inputs; the sensors ask for its true state at rig times.
Load mass and accumulator pre-charge are set on it directly (on the real rig a person changes them).
Its parameters are its own "true" ones (the nominal file by default), so the plant and the model
that watches it can disagree, as a real actuator and its model do.

Timing: the model is advanced in chunks (`chunk_s`, default 20 ms) on an output grid of `rate_hz`.
In real time a background thread keeps the computed horizon `lead_s` ahead of the wall clock; on a
virtual clock nothing runs ahead of demand: `sample(t)` computes up to t. A change of input at rig
time t_c takes effect exactly at t_c: anything computed beyond t_c (never yet read in real time,
since readers only ask for t <= now) is discarded and recomputed from the saved chunk state.

Sensor noise, quantisation and bandwidth belong to each simulated instrument, not to the plant.
"""

from __future__ import annotations

import bisect
import contextlib
import os
import math
import threading
from collections.abc import Callable
from dataclasses import dataclass, replace
from typing import Protocol

import numpy as np

from model import Conditions, Model, Params, SampledDrive, SineDrive, State, load_params

#: channels the plant serves (SI units, pressures gauge)
CHANNELS: dict[str, str] = {
    "p_ch": "Pa",
    "p_h": "Pa",
    "p_l": "Pa",
    "p_acc": "Pa",
    "x_L": "m",
    "v_L": "m/s",
    "i": "A",
    "U": "V",
    "flow": "m^3/s",
    "volume": "m^3",
}
WAVEFORM_SAMPLES_MAX = 20_001  # per chunk (1 MS/s at 20 ms): faster than that is aliased
#: the compute-ahead thread's nice value, the instruments' (0): a niced thread that holds the GIL
#: (its Python between integrations) and is then preempted by the machine's other work stalls every
#: thread of the process until it runs again (SYNC gaps of 0.3 s seen at load 9 with nice 10)
PLANT_NICE = 0
_FROM_MODEL = ("p_ch", "p_h", "p_l", "p_acc", "x_L", "v_L", "i", "U", "flow")
#: also kept (not a sensor's): what the end-stop test balances, the pump's outflow and outlet node
_INTERNAL = ("q_out", "p_th")
#: an end stop holds the piston as static friction no force on this rig reaches would (N): eq 36
#: with F_s this large is the stop (in the stick band the piston's acceleration is exactly 0)
HOLD_N = 1.0e5
#: the compute-ahead lead for CHANGE_HOLD_S after an input change (a ramp's settings come 20 ms
#: apart): what is computed beyond the next change is thrown away, ~50 ms of model per change
#: at the full lead_s (a sweep's ramps made the plant compute 1.1-1.3 s of model a second)
CHANGE_LEAD_S = 0.02
CHANGE_HOLD_S = 0.1
XL, VL, PH, PACC = 17, 18, 15, 16  # state indices (model/kernel.py)


class GeneratorWaveform(Protocol):
    """A generator output that is not a plain sine (burst, modulation, clipped by limits): the
    volts at the amplifier input at rig times t, and the sampling step that resolves it."""

    @property
    def max_step_s(self) -> float: ...

    def __call__(self, t: np.ndarray) -> np.ndarray: ...


@dataclass(frozen=True)
class PlantInputs:
    """What the instruments apply: generator settings and output, amplifier state; `waveform`
    (when not None) is what the generator delivers instead of the sine of the first three."""

    frequency_hz: float = 0.0
    vpp_v: float = 0.0
    offset_v: float = 0.0
    output_on: bool = False
    amp_enabled: bool = False
    gain: float = 1.0
    waveform: GeneratorWaveform | Callable[[np.ndarray], np.ndarray] | None = None


class Plant:
    def __init__(
        self,
        params: Params | None = None,
        *,
        clock,
        seed: int = 0,
        accumulator_pa: float = 0.4e6,
        load_kg: float = 0.0,
        chunk_s: float = 0.02,
        rate_hz: float = 10_000.0,
        lead_s: float = 0.05,
        keep_s: float = 5.0,
        ends_m: tuple[float, float] | None = None,
    ):
        self.params = params or load_params()
        self.model = Model(self.params)
        self.ends_m = _checked_ends(ends_m, self.params.l_0)
        self._held = Model(self.params.replace(F_s=HOLD_N)) if self.ends_m else self.model
        self.clock = clock
        self.seed = seed
        self.chunk_s, self.rate_hz, self.lead_s, self.keep_s = chunk_s, rate_hz, lead_s, keep_s
        self._inputs = PlantInputs()
        self._phase0 = 0.0  # generator phase = 2 pi f t + phase0 (continuous)
        self._offsets: dict[str, float] = {}
        self._lock = threading.RLock()
        self._cond = Conditions(
            frequency_hz=0.0, vpp_v=0.0, bias_v=0.0, accumulator_pa=accumulator_pa, load_kg=load_kg
        )
        t0 = clock.now()
        self.t_start = t0  # rig time the plant began at: nothing exists before
        self._volume_base = 0.0  # volume pumped before the last re-centring
        self._state = self.model.start(self._cond, self._drive(), t0=t0)
        self._chunks: list[tuple[float, State, np.ndarray, dict[str, np.ndarray]]] = []
        self._starts: list[float] = []  # chunk start times, for bisect
        self._thread: threading.Thread | None = None
        self._stop = threading.Event()
        self.error: BaseException | None = None
        self.revision = 0  # bumped by every change of input: readers' caches go stale
        self._changed_at = -math.inf  # rig time of the latest change of input (_lead)
        # sample()'s per-SYNC path: the last chunk it read, its times as a Python list and its
        # values as one (time, CHANNELS) array, made once per chunk; a SYNC converts the two rows
        # either side of its time (no numpy scalar per SYNC, nor the whole chunk's ~1000 floats)
        self._rows_of: dict[str, np.ndarray] | None = None
        self._times: list[float] = []
        self._rows: np.ndarray = np.empty((0, len(CHANNELS)))

    # ---------------------------------------------------------------- inputs
    def _drive(self) -> SineDrive:
        s = self._inputs
        if not (s.output_on and s.amp_enabled):
            return SineDrive(0.0, 0.0, 0.0)
        return SineDrive(s.frequency_hz, s.vpp_v * s.gain, s.offset_v * s.gain, self._phase0)

    def _apply(self, t_c: float, **changes) -> None:
        with self._lock:
            self._rollback(t_c)
            old = self._inputs
            new = replace(old, **changes)
            if new.frequency_hz != old.frequency_hz:  # keep the generator's phase continuous
                phase = 2.0 * math.pi * old.frequency_hz * t_c + self._phase0
                self._phase0 = math.fmod(
                    phase - 2.0 * math.pi * new.frequency_hz * t_c, 2.0 * math.pi
                )
            self._inputs = new
            self._state = replace(self._state, drive=self._drive())

    def set_generator(
        self,
        *,
        frequency_hz: float,
        vpp_v: float,
        offset_v: float,
        output_on: bool,
        waveform: GeneratorWaveform | None = None,
    ) -> None:
        """The generator's sine (as delivered), or with `waveform` the output it delivers
        instead (sampled chunk by chunk at its `max_step_s`, at most the plant's own step, at
        most `WAVEFORM_SAMPLES_MAX` per chunk)."""
        self._apply(
            self.clock.now(),
            frequency_hz=float(frequency_hz),
            vpp_v=float(vpp_v),
            offset_v=float(offset_v),
            output_on=bool(output_on),
            waveform=waveform,
        )

    def _chunk_state(self, state: State, t0: float, t1: float) -> State:
        """`state` with the drive of the chunk t0..t1: a waveform input sampled over it."""
        s = self._inputs
        if s.waveform is None or not (s.output_on and s.amp_enabled):
            return state
        step = min(1.0 / self.rate_hz, float(getattr(s.waveform, "max_step_s", 1.0 / self.rate_hz)))
        n = min(max(2, int(math.ceil((t1 - t0) / step)) + 1), WAVEFORM_SAMPLES_MAX)
        t = np.linspace(t0, t1, n)
        return replace(state, drive=SampledDrive(t, s.gain * np.asarray(s.waveform(t), float)))

    def set_amplifier(self, *, enabled: bool, gain: float) -> None:
        self._apply(self.clock.now(), amp_enabled=bool(enabled), gain=float(gain))

    @property
    def inputs(self) -> PlantInputs:
        return self._inputs

    # ----------------------------------------------------- person-set conditions
    def set_load(self, kg: float) -> None:
        """Change the load mass (the piston keeps its motion; a person adds or removes weights)."""
        if not (0.0 <= kg <= 1000.0):
            raise ValueError(f"load {kg} kg outside 0..1000 kg")
        with self._lock:
            t_c = self.clock.now()
            self._rollback(t_c)
            self._cond = replace(self._cond, load_kg=float(kg))
            self._state = replace(self._state, conditions=self._cond)

    def set_accumulator(self, pa_gauge: float) -> None:
        """Recharge the accumulator: the hydraulics restart from rest at the new pre-charge."""
        if not (0.0 <= pa_gauge <= 50e6):
            raise ValueError(f"accumulator pressure {pa_gauge} Pa outside 0..50 MPa")
        with self._lock:
            t_c = self.clock.now()
            self._rollback(t_c)
            self._volume_base += self.params.A_L * float(self._state.y[17])
            self._cond = replace(self._cond, accumulator_pa=float(pa_gauge))
            self._state = self.model.start(self._cond, self._drive(), t0=t_c)

    def recentre(self) -> None:
        """Bring the cylinder piston back to mid-stroke (x_L = 0), as the rig's operator does
        between steps; the pumped volume keeps counting."""
        self.recentre_to(0.0)

    def recentre_to(self, x_m: float) -> None:
        """The operator pushes the piston to x_L = x_m (inside the end stops); the pumped volume
        keeps counting."""
        lo, hi = self.ends_m or (-math.inf, math.inf)
        if not (math.isfinite(x_m) and lo <= x_m <= hi):
            raise ValueError(
                f"x_L = {x_m} m is outside the cylinder's end stops {lo:g} .. {hi:g} m"
            )
        with self._lock:
            t_c = self.clock.now()
            self._rollback(t_c)
            y = self._state.y.copy()
            self._volume_base += self.params.A_L * (y[XL] - x_m)
            y[XL] = float(x_m)
            self._state = replace(self._state, y=y)

    def inject_pressure_offset(self, channel: str, add_pa: float) -> None:
        """Fault injection: add a pressure to one channel's true value (an over-pressure)."""
        if channel not in ("p_ch", "p_h", "p_l", "p_acc"):
            raise ValueError(f"not a pressure channel: {channel}")
        self._offsets[channel] = float(add_pa)
        self.revision += 1

    def inject_scheduled(self, fault: str, value: float | None) -> None:
        """One fault of the rig file's schedule: "pressure_offset_<channel>", `value` Pa."""
        if value is None:
            raise ValueError(f"plant: fault {fault!r} needs a value (Pa)")
        self.inject_pressure_offset(fault.removeprefix("pressure_offset_"), value)

    # ------------------------------------------------------------- computing
    def _rollback(self, t_c: float) -> None:
        """Discard everything computed beyond t_c and bring the state exactly to t_c (every
        change of input starts here; values read beyond t_c before it are stale: revision)."""
        self.revision += 1
        self._changed_at = t_c
        if self._state.t <= t_c:
            self._compute_until(t_c, exact=True)
            return
        k = bisect.bisect_right(self._starts, t_c) - 1
        if k < 0:
            raise RuntimeError(f"plant cannot go back to t = {t_c:.6f} s: not kept any more")
        t_k, state_k, _, _ = self._chunks[k]
        del self._chunks[k:]
        del self._starts[k:]
        self._state = state_k  # with the inputs that held then; recompute up to t_c
        self._compute_until(t_c, exact=True)

    def _compute_until(self, t_end: float, exact: bool = False) -> None:
        while self._state.t < t_end - 1e-12:
            t0 = self._state.t
            t1 = t_end if exact else t0 + self.chunk_s
            t1 = min(t1, t0 + self.chunk_s)
            n = max(2, int(round((t1 - t0) * self.rate_hz)) + 1)
            t_out = _grid(t0, t1, n)
            start_state = self._chunk_state(self._state, t0, t1)
            self._state, t_out, vals = self._advance(start_state, t1, t_out)
            vals["volume"] = self._volume_base + self.params.A_L * vals["x_L"]
            self._chunks.append((t0, start_state, t_out, vals))
            self._starts.append(t0)
        self._forget()

    # ------------------------------------------------------------- end stops
    def _model_at(self, s: State) -> Model:
        """At an end stop with the net force pushing into it: the held model (the stop carries
        the force); anywhere else, or pulled away from the stop: the free one."""
        if self.ends_m is None:
            return self.model
        lo, hi = self.ends_m
        x = float(s.y[XL])
        if lo < x < hi:
            return self.model
        # eq 35's drive at rest (p_l = p_acc: eq 32 with q_L = 0)
        m_L = self.params.m_pist + s.conditions.load_kg
        F = (float(s.y[PH]) - float(s.y[PACC])) * self.params.A_L - m_L * self.params.g
        return self._held if (F >= 0.0 if x >= hi else F <= 0.0) else self.model

    def _advance(
        self, start: State, t1: float, t_out: np.ndarray
    ) -> tuple[State, np.ndarray, dict[str, np.ndarray]]:
        """One chunk from `start` to t1, cut short where the piston reaches an end stop: the
        piston stopped there (x_L at the end, v_L = 0), held from then on (_model_at)."""
        model = self._model_at(start)
        state, r = model.advance(start, t1, t_out=t_out)
        vals = {k: r[k] for k in _FROM_MODEL + _INTERNAL}
        if self.ends_m is None or model is self._held:
            return state, t_out, vals
        lo, hi = self.ends_m
        x = vals["x_L"]
        if lo <= x.min() and x.max() <= hi:  # (two reductions, no temporaries)
            return state, t_out, vals
        beyond = (x > hi) | (x < lo)
        k = max(int(np.argmax(beyond)), 1)
        end = hi if x[k] > hi else lo
        w = (end - x[k - 1]) / (x[k] - x[k - 1]) if x[k] != x[k - 1] else 1.0
        t_hit = float(t_out[k - 1] + min(max(w, 0.0), 1.0) * (t_out[k] - t_out[k - 1]))
        t_hit = max(t_hit, float(t_out[0]) + 1e-9)
        t2 = np.append(t_out[t_out < t_hit], t_hit)
        state, r = model.advance(start, t_hit, t_out=t2)
        vals = {k: r[k].copy() for k in _FROM_MODEL + _INTERNAL}
        vals["x_L"] = np.clip(vals["x_L"], lo, hi)
        vals["v_L"][-1] = vals["flow"][-1] = 0.0
        y = state.y.copy()
        y[XL], y[VL] = end, 0.0
        return replace(state, y=y), t2, vals

    def _forget(self) -> None:
        """Drop what nobody will ask for any more (older than keep_s)."""
        horizon = self.clock.now() - self.keep_s
        while len(self._chunks) > 2 and self._chunks[1][2][-1] < horizon:
            self._chunks.pop(0)
            self._starts.pop(0)

    def _ensure(self, t: float) -> None:
        with self._lock:
            if self._state.t < t:
                # in real time up to now, no further (the background thread computes whole
                # chunks ahead): a reader right after an input change (the CAN nodes at the
                # next SYNCs, carried in batches up to now) waits for a few milliseconds of
                # plant, not a whole chunk, and the batch's later SYNCs find theirs computed;
                # on a virtual clock, whole chunks until t is reached (as before)
                if self.clock.virtual:
                    self._compute_until(t)
                else:
                    self._compute_until(max(t, self.clock.now()), exact=True)
            elif not self._chunks:  # nothing computed yet (t = the state's own time,
                self._compute_until(self._state.t + self.chunk_s)  # e.g. at power-on): one chunk

    # --------------------------------------------------------------- reading
    def samples(self, t: np.ndarray, keys=None) -> dict[str, np.ndarray]:
        """True values at rig times t (computed on demand; blocks until they are); `keys`: only
        these channels (default all)."""
        t = np.atleast_1d(np.asarray(t, dtype=float))
        if self.error:
            raise RuntimeError("plant failed") from self.error
        with self._lock:  # (one hold: an input change between computing and
            self._ensure(float(t.max()))  # reading once took the data away: "no data")
            k0 = max(0, bisect.bisect_right(self._starts, float(t.min())) - 1)
            k1 = bisect.bisect_right(self._starts, float(t.max()))
            chunks = self._chunks[k0:k1]
            if not chunks or chunks[0][2][0] > t.min() + 1e-12:
                raise RuntimeError(f"plant has no data at t = {t.min():.6f} s any more")
            tt = np.concatenate([c[2] for c in chunks])
            out = {}
            for key in keys or CHANNELS:  # (or _INTERNAL's)
                v = np.concatenate([c[3][key] for c in chunks])
                out[key] = np.interp(t, tt, v) + self._offsets.get(key, 0.0)
        return out

    def sample(self, t: float) -> dict[str, float]:
        """True values at one rig time (the per-SYNC path: one chunk, no concatenation)."""
        if self.error:
            raise RuntimeError("plant failed") from self.error
        with self._lock:
            if self._state.t < t or not self._chunks:  # (what _ensure would do: anything)
                self._ensure(t)
            k = bisect.bisect_right(self._starts, t) - 1
            if k < 0:
                raise RuntimeError(f"plant has no data at t = {t:.6f} s any more")
            times, rows = self._lists(k)
            if t > times[-1] and k + 1 < len(self._chunks):
                times, rows = self._lists(k + 1)
            j = min(max(bisect.bisect_left(times, t), 1), len(times) - 1)  # (searchsorted's j)
            t0 = times[j - 1]
            w = (t - t0) / (times[j] - t0)
            left, right = rows[j - 1 : j + 1].tolist()
            out = {c: a + w * (b - a) for c, a, b in zip(CHANNELS, left, right)}
            for key, add in self._offsets.items():
                out[key] += add
        return out

    def _lists(self, k: int) -> tuple[list[float], np.ndarray]:
        """Chunk k's times as a Python list and its values per time (CHANNELS order) as one
        array, made once per chunk (the last one asked for is kept)."""
        _, _, tt, vals = self._chunks[k]
        if vals is not self._rows_of:
            self._rows_of, self._times = vals, tt.tolist()
            self._rows = np.array([vals[key] for key in CHANNELS]).T
        return self._times, self._rows

    @property
    def conditions(self) -> Conditions:
        return self._cond

    # ------------------------------------------------------------ real time
    def start(self) -> None:
        """In real time, keep the horizon lead_s ahead of the clock in a background thread
        (the model releases the GIL while it integrates). On a virtual clock: nothing to start."""
        if self.clock.virtual or self._thread:
            return
        self._stop.clear()
        self._thread = threading.Thread(target=self._run, name="plant", daemon=True)
        self._thread.start()

    def _run(self) -> None:
        from drivers.core.threads import name_this_thread

        name_this_thread("plant")
        # the integration runs in compiled code without the GIL; the Python around it holds the
        # GIL, so this thread must not be starved while the instruments' threads wait for it
        if PLANT_NICE:
            with contextlib.suppress(OSError, AttributeError):
                os.setpriority(os.PRIO_PROCESS, threading.get_native_id(), PLANT_NICE)
        try:
            while not self._stop.wait(self.chunk_s / 2):
                now = self.clock.now()
                self._compute_ahead(now + self._lead(now))
        except BaseException as e:  # noqa: BLE001 - surfaced to readers by samples()
            self.error = e

    def _lead(self, now: float) -> float:
        """How far ahead of `now` the background thread computes: `lead_s`, or CHANGE_LEAD_S
        within CHANGE_HOLD_S of an input change (more changes may follow: a ramp)."""
        if now - self._changed_at < CHANGE_HOLD_S:
            return min(self.lead_s, CHANGE_LEAD_S)
        return self.lead_s

    def _compute_ahead(self, t_end: float) -> None:
        """The background thread's way forward: each chunk is integrated *outside* the lock (the
        model releases the GIL), so that a sensor asking for a time already computed never waits
        for the next chunk (holding the lock for it made every SYNC's answer wait 1-10 ms at
        times); a chunk computed while an input changed (the revision moved) is dropped."""
        while not self._stop.is_set():
            with self._lock:
                start, rev, base = self._state, self.revision, self._volume_base
            if start.t >= t_end - 1e-12:
                return
            t0 = start.t
            t1 = t0 + self.chunk_s
            t_out = _grid(t0, t1, max(2, int(round((t1 - t0) * self.rate_hz)) + 1))
            run = self._chunk_state(start, t0, t1)
            state, t_out, vals = self._advance(run, t1, t_out)
            vals["volume"] = base + self.params.A_L * vals["x_L"]
            with self._lock:
                if self.revision != rev or self._state is not start:
                    continue  # an input changed meanwhile: start again from it
                self._chunks.append((t0, run, t_out, vals))
                self._starts.append(t0)
                self._state = state
                self._forget()

    def stop(self) -> None:
        self._stop.set()
        if self._thread:
            self._thread.join(timeout=2.0)
            self._thread = None


_STEPS: dict[int, np.ndarray] = {}  # n -> arange(n) as floats (the chunk grids' steps)


def _grid(t0: float, t1: float, n: int) -> np.ndarray:
    """``np.linspace(t0, t1, n)`` bit for bit (numpy's own steps: arange(n) * step + t0, the
    last point t1), without its Python layers: once per chunk on the plant's thread."""
    step = (t1 - t0) / (n - 1)
    if step == 0.0 or not math.isfinite(step):
        return np.linspace(t0, t1, n)
    k = _STEPS.get(n)
    if k is None:
        k = np.arange(n, dtype=float)
        if n <= 4096:  # (a chunk's grid: at most rate_hz x chunk_s + 1 points)
            _STEPS[n] = k
    t = k * step
    t += t0
    t[-1] = t1
    return t


def _checked_ends(ends_m: tuple[float, float] | None, l_0: float) -> tuple[float, float] | None:
    """The end stops (low, high) in x_L [m]: low above -l_0, where the model's high side would
    hold no fluid (eq 31: V_h = A_L (l_0 + x_L)), and 0 between them (the plant starts there)."""
    if ends_m is None:
        return None
    lo, hi = float(ends_m[0]), float(ends_m[1])
    if not (-l_0 < lo < 0.0 < hi):
        raise ValueError(
            f"cylinder end stops x_L {lo:g} .. {hi:g} m: the low one must lie between -l_0 = "
            f"{-l_0:g} m (no fluid left on the high side, eq 31) and 0, the high one above 0"
        )
    return lo, hi
