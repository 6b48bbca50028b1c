"""Recording a run with rerun (``--rerun FILE.rrd``, ``--rerun-connect [URL]``).

A :class:`Recorder` only reads the simulation (STYLE.md item 8): it never drives the step.
Hand it to ``Simulation.run(steps, callback=recorder)`` and it logs, after every step:

=============================  ==========================================================
entity                         what
=============================  ==========================================================
``world/particles``            ``Points3D``: live particles, coloured by temperature, radius
                               ``particle_radius``
``world/floor``                ``Points3D``, once: the floor boundary particles (eq. 2.17)
``world/emitter``              ``LineStrips3D``, once: the emitter disc's rim (eq. 2.47)
``world/domain``               ``LineStrips3D``, once: the domain's edges
``scene/preset``               ``TextDocument``, once: the scene as a preset (TOML)
``scene/params``               ``TextDocument``, once: every resolved parameter (JSON)
``stats/particles``            live particles
``stats/size``                 filtered AABB ``lx, ly, lz`` (normalised; costs a neighbour
                               search, so every ``size_every`` steps)
``stats/temperature``          ``T min, T max`` of the live particles (K)
``stats/deleted``              cumulative deletions ``cooled, walls``
``stats/heat/iterations``      thermal solver iterations of this step
``stats/heat/residual``        its relative residual
``stats/heat/dt_lambda_max``   dt * lambda_max, where the thermal solver reports it
``stats/pbf/density_error``    mean ``|C|`` after each PBF iteration of this step (eq. 2.33)
``timing/stages``              seconds spent in each stage this step (one named series per
                               stage that runs, in the step's order)
``timing/step``                seconds of the whole step
``timing/recorder``            seconds the recorder itself spent on the previous step
``frames/image``               ``Image`` from :meth:`Recorder.log_frame` (rendered frames)
=============================  ==========================================================

Timelines: ``step`` (sequence) and ``sim_time`` (duration, seconds).  The recorder uses its own
``rr.RecordingStream``, never rerun's global one.

**Files appear only when a run ends normally.**  The recording is written to
``NAME.partial-PID.rrd`` next to ``NAME.rrd`` and renamed on :meth:`Recorder.close` with
``ok=True``; a run that fails (``close(ok=False)``) keeps the partial file, which is a valid
recording of the failure, and says where it is; a killed run leaves only the partial file.

Off by default and free when off: this module imports rerun only when a recorder is made.

Wiring into a command::

    @rerun_options
    def simulate(..., **kwargs):
        rr_opts = pop_rerun_options(kwargs)
        sim = Simulation(scene)
        rec = recorder_from_options(rr_opts, sim)       # None when neither option was given
        try:
            sim.run(steps, callback=chain(lambda s: progress.update(), rec))
            if rec is not None:
                rec.close()                              # renames FILE.rrd into place
        finally:
            if rec is not None:
                rec.close(ok=False)                      # no-op after a normal close
        timings["recorder_seconds"] = rec.seconds if rec is not None else 0.0
"""
from __future__ import annotations

import json
import math
import os
import time
from pathlib import Path
from typing import Any, Callable, Mapping

import click
import numpy as np

from .config.params import BadInput

#: Seconds :meth:`Recorder.close` waits for rerun to flush and close before giving up (the
#: process then exits without it; the partial file stays under its partial name).
CLOSE_TIMEOUT = 10.0

#: rerun's own default viewer address (``rerun`` listens there).
DEFAULT_URL = "rerun+http://127.0.0.1:9876/proxy"
URL_SCHEMES = ("rerun://", "rerun+http://", "rerun+https://")

def recorder_from_options(opts: Mapping[str, Any], sim=None) -> "Recorder | None":
    """The recorder the rerun options ask for, or ``None`` (then rerun is not even imported).

    ``opts`` holds the keys of :data:`RERUN_KEYS` (other keys are ignored).  With ``sim``
    the static entities (scene, floor, emitter, domain) are logged at once.
    """
    path = opts.get("rerun")
    url = opts.get("rerun_connect")
    if not path and not url:
        return None
    every = opts.get("rerun_size_every")
    rec = Recorder(path or None, connect=url or False, size_every=1 if every is None else every)
    if sim is not None:
        try:
            rec.begin(sim)
        except BaseException:  # Ctrl-C while the static entities are logged: still closed, and said
            rec.close(ok=False)
            raise
    return rec


def chain(*callbacks: Callable | None) -> Callable:
    """One step callback that calls each given (non-None) callback in turn."""
    fns = [c for c in callbacks if c is not None]

    def callback(sim) -> None:
        for fn in fns:
            fn(sim)

    return callback


# --------------------------------------------------------------------------- colours
#: Temperature ramp for the particles, burnout (T_min) -> emission (T0): dark red, red,
#: orange, pale yellow.  A viewing aid only (the renderer owns the thesis's ramp, fig. 2.22).
_RAMP_T = np.array([0.0, 0.35, 0.7, 1.0])
_RAMP_RGB = np.array([[70, 0, 0], [210, 40, 0], [255, 150, 20], [255, 240, 170]], dtype=np.float64)


def temperature_colours(T: np.ndarray, t_low: float, t_high: float) -> np.ndarray:
    """RGBA uint8 colours of temperatures ``T`` on :data:`_RAMP_RGB` over ``[t_low, t_high]``."""
    span = t_high - t_low if t_high > t_low else 1.0
    t = np.clip((np.asarray(T, dtype=np.float64) - t_low) / span, 0.0, 1.0)
    out = np.empty((len(t), 4), dtype=np.uint8)
    for c in range(3):
        out[:, c] = np.interp(t, _RAMP_T, _RAMP_RGB[:, c]).astype(np.uint8)
    out[:, 3] = 255
    return out


def _circle(radius: float, height: float, segments: int = 64) -> np.ndarray:
    phi = np.linspace(0.0, 2.0 * math.pi, segments + 1)
    return np.stack([radius * np.cos(phi), np.full_like(phi, height), radius * np.sin(phi)], axis=1)


def _box_edges(lo: np.ndarray, hi: np.ndarray) -> list[np.ndarray]:
    corners = np.array([[x, y, z] for x in (lo[0], hi[0]) for y in (lo[1], hi[1]) for z in (lo[2], hi[2])])
    edges = []
    for i in range(8):
        for j in range(i + 1, 8):
            if np.count_nonzero(corners[i] != corners[j]) == 1:
                edges.append(np.stack([corners[i], corners[j]]))
    return edges


# --------------------------------------------------------------------------- recorder
class Recorder:
    """Logs a :class:`~flamecli.solver.Simulation` to a rerun file and/or a viewer.

    ``Recorder(path)`` records to ``path`` (must end in ``.rrd``; written as
    ``NAME.partial-PID.rrd`` until :meth:`close`); ``Recorder(connect=True)`` or
    ``Recorder(connect=URL)`` streams to a viewer; both together do both.  ``size_every``:
    log the flame's size every that many steps (0: never).  ``seconds`` is the recorder's own
    cost so far (logging, colour mapping and its size measurements).
    """

    def __init__(self, path: str | os.PathLike | None = None, *, connect: bool | str = False,
                 size_every: int = 1, application_id: str = "flamecli", recording_id: str | None = None):
        if path is None and not connect:
            raise BadInput("a recorder needs a file (--rerun FILE.rrd) or a viewer (--rerun-connect)")
        if int(size_every) < 0:
            raise BadInput(f"--rerun-size-every {size_every}: must be zero (never) or more")
        self.size_every = int(size_every)
        self.seconds = 0.0
        self.steps_logged = 0
        self.path: Path | None = None
        self.temp_path: Path | None = None
        self.url: str | None = None
        if path is not None:
            self.path = Path(path)
            if self.path.suffix != ".rrd":
                raise BadInput(f"--rerun {str(path)!r}: the file name must end in .rrd")
            from .io import probe_writable

            probe_writable(self.path, "--rerun")  # /proc and full disks fail here, before the run
            self.temp_path = self.path.with_name(f"{self.path.stem}.partial-{os.getpid()}.rrd")
        if connect:
            self.url = DEFAULT_URL if connect is True else str(connect)
            if not self.url.startswith(URL_SCHEMES):
                raise BadInput(f"--rerun-connect {self.url!r}: the URL must start with "
                               f"{', '.join(URL_SCHEMES)} (e.g. {DEFAULT_URL})")
        start = time.perf_counter()
        try:
            import rerun as rr  # only here: no rerun import while recording is off
        except ImportError as exc:
            raise BadInput(f"recording needs rerun-sdk ({exc}); install it with "
                           "`pip install 'flamecli[rerun]'`") from None

        self._rr = rr
        self.stream = rr.RecordingStream(application_id, recording_id=recording_id)
        if self.temp_path is not None and self.url is not None:
            self.stream.set_sinks(rr.FileSink(str(self.temp_path)), rr.GrpcSink(self.url))
        elif self.temp_path is not None:
            self.stream.save(str(self.temp_path))
        else:
            self.stream.connect_grpc(self.url)  # returns at once, even with no viewer yet
        self._began = False
        self._closed = False
        self._stages: list[str] = []
        self._last_stages: dict[str, float] = {}
        self._last_wall = 0.0
        self._last_cost = 0.0
        self.seconds += time.perf_counter() - start

    # ------------------------------------------------------------------ logging
    def begin(self, sim) -> None:
        """Log what does not change during the run (scene, floor, emitter, domain) and take
        the stage clocks' baseline.  Called by the first :meth:`log_step` if not before."""
        if self._began:
            return
        start = time.perf_counter()
        rr, rs = self._rr, self.stream
        from .config.presets import to_toml

        p = sim.params
        try:
            preset = to_toml(sim.scene.to_preset())
        except TypeError as exc:  # a value TOML cannot hold: say so instead of failing the run
            preset = f"# scene not representable as TOML: {exc}\n"
        rs.log("scene/preset", rr.TextDocument(f"```toml\n{preset}```", media_type=rr.MediaType.MARKDOWN),
               static=True)
        from .io import clean_json

        params = json.dumps(clean_json(dict(p)), indent=2, sort_keys=True)
        rs.log("scene/params", rr.TextDocument(f"```json\n{params}\n```", media_type=rr.MediaType.MARKDOWN),
               static=True)
        if len(sim.boundary):
            rs.log("world/floor", rr.Points3D(np.asarray(sim.boundary, dtype=np.float32),
                                              radii=float(p["particle_radius"]), colors=[120, 120, 120, 255]),
                   static=True)
        rs.log("world/emitter", rr.LineStrips3D([_circle(p["emitter_radius"], p["emit_height"])],
                                                colors=[80, 160, 255, 255]), static=True)
        rs.log("world/domain", rr.LineStrips3D(_box_edges(sim.domain_low, sim.domain_high),
                                               colors=[90, 90, 90, 255]), static=True)
        rs.log("stats/size", rr.SeriesLines(names=["lx", "ly", "lz"]), static=True)
        rs.log("stats/temperature", rr.SeriesLines(names=["T min", "T max"]), static=True)
        rs.log("stats/deleted", rr.SeriesLines(names=["cooled", "walls"]), static=True)
        n_iter = int(p.get("pbf_iterations", 0) or 0)
        if n_iter > 0:
            rs.log("stats/pbf/density_error",
                   rr.SeriesLines(names=[f"iteration {i + 1}" for i in range(n_iter)]), static=True)
        self._stages = list(sim.stages_run)
        rs.log("timing/stages", rr.SeriesLines(names=self._stages), static=True)
        self._last_stages = dict(sim.stats.stage_seconds)
        self._last_wall = sim.stats.wall_seconds
        self._began = True
        self.seconds += time.perf_counter() - start

    def log_step(self, sim) -> None:
        """Log the state after the step just taken (the callback of ``Simulation.run``)."""
        if self._closed:
            raise RuntimeError("the recorder is closed")
        if not self._began:
            self.begin(sim)
        start = time.perf_counter()
        rr, rs = self._rr, self.stream
        p = sim.params
        st = sim.stats
        s = sim.state
        rs.set_time("step", sequence=int(sim.step_index))
        rs.set_time("sim_time", duration=float(sim.time))
        n = int(s.n)
        colours = temperature_colours(s.T, p["burnout_temperature"], p["emit_temperature"])
        rs.log("world/particles", rr.Points3D(np.asarray(s.x, dtype=np.float32), colors=colours,
                                              radii=float(p["particle_radius"])))
        rs.log("stats/particles", rr.Scalars(float(n)))
        if n:
            rs.log("stats/temperature", rr.Scalars([float(s.T.min()), float(s.T.max())]))
        rs.log("stats/deleted", rr.Scalars([float(st.deleted_cooled), float(st.deleted_walls)]))
        if self.size_every and sim.step_index % self.size_every == 0:
            size = sim.size()
            rs.log("stats/size", rr.Scalars([size["lx"], size["ly"], size["lz"]]))
        if sim.enabled.get("heat"):
            rs.log("stats/heat/iterations", rr.Scalars(float(st.last_heat_iterations)))
            rs.log("stats/heat/residual", rr.Scalars(float(st.last_heat_residual)))
            if st.dt_lambda_max is not None:
                rs.log("stats/heat/dt_lambda_max", rr.Scalars(float(st.dt_lambda_max)))
        if st.density_error:
            rs.log("stats/pbf/density_error", rr.Scalars([float(e) for e in st.density_error]))
        rs.log("timing/stages", rr.Scalars([st.stage_seconds[name] - self._last_stages.get(name, 0.0)
                                            for name in self._stages]))
        self._last_stages = dict(st.stage_seconds)
        rs.log("timing/step", rr.Scalars(st.wall_seconds - self._last_wall))
        self._last_wall = st.wall_seconds
        rs.log("timing/recorder", rr.Scalars(self._last_cost))
        self.steps_logged += 1
        self._last_cost = time.perf_counter() - start
        self.seconds += self._last_cost

    __call__ = log_step

    def log_frame(self, image: np.ndarray, step: int | None = None, *, sim_time: float | None = None,
                  entity: str = "frames/image") -> None:
        """Log a rendered frame (``(H, W, 4)`` or ``(H, W, 3)`` uint8) at ``step`` (default:
        the time of the last logged step)."""
        if self._closed:
            raise RuntimeError("the recorder is closed")
        start = time.perf_counter()
        img = np.asarray(image)
        if img.dtype != np.uint8 or img.ndim != 3 or img.shape[2] not in (3, 4):
            raise ValueError(f"log_frame expects an (H, W, 4) or (H, W, 3) uint8 image, got "
                             f"{img.dtype} {img.shape}")
        if step is not None:
            self.stream.set_time("step", sequence=int(step))
        if sim_time is not None:
            self.stream.set_time("sim_time", duration=float(sim_time))
        self.stream.log(entity, self._rr.Image(img, color_model="RGBA" if img.shape[2] == 4 else "RGB"))
        self.seconds += time.perf_counter() - start

    # ------------------------------------------------------------------ closing
    def close(self, ok: bool = True) -> Path | None:
        """Flush and finish.  ``ok``: the run ended normally, so the file is renamed to its
        final name (returned).  Otherwise the partial file is kept (returned) and named on
        stderr.  Calling it again does nothing and returns ``None``."""
        if self._closed:
            return None
        self._closed = True
        start = time.perf_counter()
        finished = self._finish_stream()
        self.seconds += time.perf_counter() - start
        if self.temp_path is None:
            return None
        if ok and finished:
            os.replace(self.temp_path, self.path)
            return self.path
        if ok:
            from .errors import SimulationError

            raise SimulationError("io", f"cannot write {self.path}: the recording did not finish writing "
                                        f"within {CLOSE_TIMEOUT:g} s (a full disk?); partial recording kept "
                                        f"at {self.temp_path}")
        if self.temp_path.exists():
            _warn(f"flame: rerun: the run did not finish; partial recording kept at {self.temp_path}")
            return self.temp_path
        return None

    def _finish_stream(self) -> bool:
        """Flush and disconnect (which writes the file's footer) within :data:`CLOSE_TIMEOUT`
        seconds: on a full disk rerun's disconnect can wait forever.  True when it finished."""
        import threading

        def finish() -> None:
            try:
                self.stream.flush(timeout_sec=min(5.0, CLOSE_TIMEOUT))
            except Exception as exc:  # an unreachable viewer or a failed write; the footer still follows
                _warn(f"flame: rerun: could not flush the recording ({self.url or self.temp_path}): {exc}")
            try:
                self.stream.disconnect()
            except Exception as exc:
                _warn(f"flame: rerun: could not close the recording: {exc}")

        worker = threading.Thread(target=finish, name="rerun-close", daemon=True)
        worker.start()
        worker.join(CLOSE_TIMEOUT)
        if worker.is_alive():
            _warn(f"flame: rerun: closing the recording took more than {CLOSE_TIMEOUT:g} s; gave up")
            try:  # rerun's own exit hook would wait on the same stuck sink
                self._rr.unregister_shutdown()
            except Exception:
                pass
            return False
        return True

    def __enter__(self) -> "Recorder":
        return self

    def __exit__(self, exc_type, exc, tb) -> None:
        self.close(ok=exc_type is None)


def _warn(message: str) -> None:
    click.echo(message, err=True)
