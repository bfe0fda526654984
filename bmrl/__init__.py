"""bmrl: pre-training RL policies from existing data of many MDPs, with tiMe.

``bmrl.load_agent(RUN)`` gives a finished run's zero-shot agent, ``bmrl.make_env(FAMILY, task=V)``
one MDP to act in (bmrl/agent.py).

The support package of the algorithm files (``sac.py``, ``bcq.py``, ``tiMe.py``, ``envs.py``): the
presets, the run folder, the phases, evaluation, diagnosis, the report, data in and out, and groups
of MDPs on Ray. A script or a notebook drives a run without the command line::

    from pathlib import Path
    import bmrl

    run = bmrl.Run.prepare("point", None, "smoke", 0, "cpu", Path("runs/try"))
    for phase in bmrl.PHASES:
        phase(run, bmrl.PrintProgress())
"""

from bmrl.agent import Agent, load_agent, make_env
from bmrl.errors import BadInput
from bmrl.phases import PHASES
from bmrl.progress import PrintProgress, Progress
from bmrl.run import Run

__all__ = ["PHASES", "Agent", "BadInput", "PrintProgress", "Progress", "Run", "load_agent", "make_env"]
