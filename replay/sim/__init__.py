"""The embedded MuJoCo tabletop: objects, scenes, the four task families, seven axes, the environment.

Public entry points: `replay.sim.env.TabletopEnv`, `replay.sim.tasks.tasks` / `task_by_name`,
`replay.sim.axes.CELL_AXES`, `replay.sim.perception.detect`, `replay.sim.scripted.PickPlaceController`.
"""

import os

# Headless rendering (EGL) unless the user chose a backend; must happen before mujoco is imported.
if not os.environ.get("MUJOCO_GL"):
    os.environ["MUJOCO_GL"] = "egl"
