"""Run one SPlisHSPlasH simulation in this (child) process: ``python -m spnets_gym.splishsplash._worker SPEC``.

Started by :func:`spnets_gym.splishsplash.simulate_scene`, never imported by the package: importing
``pysplishsplash`` can crash the interpreter (a clash of its bundled OpenGL libraries with the system's, see
:func:`spnets_gym.splishsplash.worker_environment`), so it happens only here, where a crash is a failed child the
parent reports. ``SPEC`` is a JSON file written by the parent:

* ``scene_file``: the SPlisHSPlasH scene (JSON) to load; ``count``: the particles its fluid block must make;
* ``inputs``: an ``.npz`` with, per sub-step ``k = 0..K``, ``translation`` ``(K+1, M, 3)``, ``rotation``
  ``(K+1, M, 4)`` (w, x, y, z), ``velocity`` and ``angular_velocity`` ``(K+1, M, 3)`` (the motion from sub-step
  ``k − 1`` to ``k``);
* ``animated``: indices of the boundary models that move; ``substeps`` per recorded frame; ``frames``;
  ``settle_steps`` (>= 1): sub-steps simulated before frame 0 is recorded;
* ``methods``: the method names the scene file's indices must have (checked against this build);
* ``settings``: solver parameters set through the API after the first sub-step (and read back);
* ``output``: where the ``.npz`` of recorded frames goes.

After every sub-step ``k`` (SPlisHSPlasH calls back then) the callback records frame ``(k − settle) / substeps``
when that is whole and not negative, and moves each animated body to its pose of sub-step ``k + 1`` with the
velocities that lead there, so that the fluid sees the body where the next step ends (as the SPNet's
collisions do). The first sub-step runs with the scene file's settings; the ``settings`` apply from the second.

Lines ``@@frame <i>`` on stdout report progress; everything else on stdout and stderr is SPlisHSPlasH's own.
"""

from __future__ import annotations

import json
import sys
import time

import numpy as np


def _check_methods(sim, fluid, methods: dict) -> None:
    listed = {"viscosity": sim.getViscosityMethods(), "surface_tension": sim.getSurfaceTensionMethods()}
    current = {"viscosity": fluid.getViscosityMethod(), "surface_tension": fluid.getSurfaceTensionMethod()}
    for kind, wanted in methods.items():
        names = [m.name for m in listed[kind]]
        index = current[kind]
        if names[index] != wanted:
            raise RuntimeError(f"SPlisHSPlasH {kind} method {index} is {names[index]!r}, expected {wanted!r} "
                               f"(this build lists {names})")


def _apply_settings(sim, fluid, settings: dict) -> None:
    """Set the solver's parameters through the API (a scene file's keys for them are not all read), then
    read each back: a value that does not stick is an error, not a silently different truth."""
    time_step = sim.getTimeStep()
    owners = {"viscosity": (fluid.getViscosityBase(), "VISCOSITY_COEFFICIENT", "Float"),
              "surface_tension": (fluid.getSurfaceTensionBase(), "SURFACE_TENSION", "Float"),
              "max_error": (time_step, "MAX_ERROR", "Float"), "max_iterations": (time_step, "MAX_ITERATIONS", "UInt")}
    for name, wanted in settings.items():
        owner, key, kind = owners[name]
        getattr(owner, f"setValue{kind}")(getattr(owner, key), wanted)
        got = getattr(owner, f"getValue{kind}")(getattr(owner, key))
        if not np.isclose(got, wanted, rtol=1e-5):
            raise RuntimeError(f"SPlisHSPlasH {name} is {got} after setting it to {wanted}")


def main(spec_path: str) -> int:
    import pysplishsplash as sph

    with open(spec_path) as f:
        spec = json.load(f)
    inputs = np.load(spec["inputs"])
    translation, rotation = inputs["translation"], inputs["rotation"]
    velocity, angular = inputs["velocity"], inputs["angular_velocity"]
    substeps, frames, settle = int(spec["substeps"]), int(spec["frames"]), int(spec["settle_steps"])
    total = settle + (frames - 1) * substeps
    count, objects = int(spec["count"]), translation.shape[1]
    out_p = np.empty((frames, count, 3), dtype=np.float32)
    out_v = np.empty((frames, count, 3), dtype=np.float32)
    out_t = np.empty((frames, objects, 3), dtype=np.float64)
    out_r = np.empty((frames, objects, 4), dtype=np.float64)
    state = {"k": 0, "done": False, "iterations": []}

    base = sph.Exec.SimulatorBase()
    base.init(useGui=False, sceneFile=spec["scene_file"], outputDir=spec["output_dir"], initialPause=False)

    def place(sim, k: int) -> None:
        """Move the animated bodies to their pose of sub-step ``k`` with the velocities that lead there."""
        for m in spec["animated"]:
            body = sim.getBoundaryModel(m).getRigidBodyObject()
            w, x, y, z = rotation[k, m]
            body.setPosition(np.asarray(translation[k, m], dtype=np.float32))
            body.setRotation(np.asarray([x, y, z, w], dtype=np.float32))  # SPlisHSPlasH: x, y, z, w
            body.setVelocity(np.asarray(velocity[k, m], dtype=np.float32))
            body.setAngularVelocity(np.asarray(angular[k, m], dtype=np.float32))
            body.updateMeshTransformation()

    def record(fluid, frame: int, k: int) -> None:
        ids = np.asarray(fluid.getFieldBuffer("id"))[:count].astype(np.int64)
        order = np.argsort(ids)
        out_p[frame] = np.asarray(fluid.getFieldBuffer("position"))[:count][order]
        out_v[frame] = np.asarray(fluid.getFieldBuffer("velocity"))[:count][order]
        out_t[frame] = translation[k]
        out_r[frame] = rotation[k]
        print(f"@@frame {frame}", flush=True)

    def on_step() -> None:  # after every sub-step
        if state["done"]:
            return
        sim = sph.Simulation.getCurrent()
        fluid = sim.getFluidModel(0)
        state["k"] += 1
        k = state["k"]
        if k == 1:
            if fluid.numActiveParticles() != count:
                raise RuntimeError(f"SPlisHSPlasH made {fluid.numActiveParticles()} particles, expected {count}")
            _check_methods(sim, fluid, spec["methods"])
            _apply_settings(sim, fluid, spec["settings"])
        state["iterations"].append(sim.getTimeStep().getNumIterations())
        if k >= settle and (k - settle) % substeps == 0:
            record(fluid, (k - settle) // substeps, k)
        if k == total:
            state["done"] = True
            return
        place(sim, k + 1)

    base.setTimeStepCB(on_step)
    started = time.perf_counter()
    base.run()
    seconds = time.perf_counter() - started
    if not state["done"]:
        raise RuntimeError(f"SPlisHSPlasH stopped after {state['k']} of {total} sub-steps")
    np.savez(spec["output"], positions=out_p, velocities=out_v, translation=out_t, rotation=out_r,
             seconds=seconds, mean_iterations=float(np.mean(state["iterations"])) if state["iterations"] else 0.0,
             version=str(getattr(sph, "__version__", "")))
    return 0


if __name__ == "__main__":  # pragma: no cover - run as a child process
    sys.exit(main(sys.argv[1]))
