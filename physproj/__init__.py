"""physproj: project kinematic human motion onto physically plausible motion."""

from .errors import FormatError, InputError, OutputError, PhysProjError, SimulationError, UsageError
from .motion import Motion, Skeleton, forward_kinematics
from .projection import project, project_batch
from .result import Attempt, ProjectionResult

__version__ = "0.1.0"

__all__ = [
    "project",
    "project_batch",
    "ProjectionResult",
    "Attempt",
    "Motion",
    "Skeleton",
    "forward_kinematics",
    "PhysProjError",
    "InputError",
    "FormatError",
    "OutputError",
    "UsageError",
    "SimulationError",
    "__version__",
]
