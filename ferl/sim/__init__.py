"""Transport-free MuJoCo simulation of the JACO2 scene: :class:`Simulator`, its commands and states.

    sim = Simulator(SimConfig())
    sim.apply(EEVelocity(v=(0.0, 0.0, -0.1), duration=1.0), cmd_id=1)
    sim.step(500)              # one simulated second at 500 Hz
    s = sim.state()            # SimState: q, dq, tau, tau_ext, fingers, rot, pos, objects, ...
    s.vector()                 # the (97,) raw state
"""

from ferl.sim.commands import (
    COMMANDS,
    Command,
    CommandError,
    EEVelocity,
    ExecuteTrajectory,
    JointTarget,
    JointVelocity,
    Push,
    Reset,
    SetObjects,
    Stop,
    command_from_parts,
)
from ferl.sim.interaction import Interaction, InteractionConfig, InteractionDetector, InteractionEvent, Tracking
from ferl.sim.simulator import HOME, PHYSICS_RATE, SimConfig, SimState, Simulator

__all__ = [
    "COMMANDS", "Command", "CommandError", "EEVelocity", "ExecuteTrajectory", "HOME", "Interaction", "InteractionConfig",
    "InteractionDetector", "InteractionEvent", "JointTarget", "JointVelocity",
    "PHYSICS_RATE", "Push", "Reset", "SetObjects", "SimConfig", "SimState", "Simulator", "Stop", "Tracking", "command_from_parts",
]
