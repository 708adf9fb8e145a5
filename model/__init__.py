"""The paper's time-domain MEHA model (pure computation, no I/O beyond reading parameter files).

Stages, one module each: `electromagnetic` (eqs 1-3), `magnetoelastic` (eqs 4-7), `hydraulic`
(eqs 8-34), `mechanical` (eqs 35-36); `kernel` assembles and integrates them; `simulate` is the API.
`warm_up` / `is_compiled` / `compile_status`: the kernel's first compile, announced (model.simulate).
"""

from ._jit import Progress
from .params import Params, ParameterError, ParameterSet, load_params
from .simulate import (
    ABLATIONS,
    COLD_COMPILE_S,
    SIGNAL_UNITS,
    CompileStatus,
    Conditions,
    Model,
    ModelError,
    OperatingPoint,
    Result,
    SampledDrive,
    SineDrive,
    State,
    WarmUp,
    compile_status,
    is_compiled,
    warm_up,
)
from model.units import M3S_TO_LPM

__all__ = [
    "Params",
    "ParameterError",
    "ParameterSet",
    "load_params",
    "ABLATIONS",
    "SIGNAL_UNITS",
    "M3S_TO_LPM",
    "Conditions",
    "Model",
    "ModelError",
    "OperatingPoint",
    "Result",
    "SampledDrive",
    "SineDrive",
    "State",
    "COLD_COMPILE_S",
    "CompileStatus",
    "Progress",
    "WarmUp",
    "compile_status",
    "is_compiled",
    "warm_up",
]
