"""The rig file's common ground: the strict model every section is, the CAN sensors' keys."""

from __future__ import annotations

from typing import TYPE_CHECKING

from pydantic import BaseModel, ConfigDict

if TYPE_CHECKING:
    pass


#: the first channel of each CAN sensor (how `eds:` names a sensor)
SENSOR_KEYS = ("p_ch", "p_h", "p_l", "p_acc", "x_L", "i_coil")


class _Strict(BaseModel):
    # NaN and inf refused here too: lax floats would take the text "nan" or "1e400"
    model_config = ConfigDict(extra="forbid", frozen=True, allow_inf_nan=False)
