"""Rerun telemetry of a run: what the controller saw and did, how it kept time, what went wrong.

The public API is re-exported here: :class:`Telemetry` (the loop's side, :mod:`.client`),
:class:`TelemetryConfig` and the command-line options for it (:mod:`.config`),
:func:`open_telemetry`, reading ``.rrd`` files back (:mod:`.rrd`), the viewer
(:mod:`.viewer`; the web viewer for a machine without a screen, :mod:`.web`), the study's
recording (:mod:`.study_rrd`) and runs compared side by side (:mod:`.compare`).

Inside: the loop packs each period into a ring in shared memory (:mod:`.ring`, rows laid
out by :mod:`.table`) and pipes what is rare (:mod:`.pipe`); a worker process
(:mod:`.worker`) owns the Rerun stream and sends the rows through the entity writer
(:mod:`.entities`), under the entity paths and blueprints of :mod:`.blueprint`, with the
arm drawn by :mod:`.geometry`. A loop reaches telemetry only through the
:class:`hil.loops.telemetry_sink.TelemetrySink` seam.

Telemetry knows no bus: it gets counters and timing as numbers and mappings.

Imports allowed: controller.arc, controller.pid, controller.errors, hil.errors
Imports forbidden: can, cantools, canopen
"""

import os as _os
import sys as _sys

if "rerun" not in _sys.modules:
    # The live file has no footer on purpose (close() adds one): keep Rerun's warning about
    # that off the console. Read once, when Rerun is imported; RUST_LOG set by the user wins.
    _os.environ.setdefault("RUST_LOG", "warn,re_log_encoding::rrd::file_sink=error")

from hil.errors import TelemetryError  # noqa: E402
from hil.telemetry.client import Telemetry, open_telemetry, telemetry_from_args  # noqa: E402
from hil.telemetry.config import (  # noqa: E402
    RBL_NAME,
    RRD_NAME,
    TelemetryConfig,
    add_telemetry_arguments,
    check_loopback_url,
    telemetry_config_from_args,
)
from hil.telemetry.rrd import (  # noqa: E402
    EntityData,
    describe_rrd,
    find_rrd,
    optimize_rrd,
    read_rrd,
    readable_copy,
    recover_rrd,
    rrd_stores,
)
from hil.telemetry.study_rrd import write_study_rrd  # noqa: E402
from hil.telemetry.viewer import ViewerProcess, free_port, start_viewer  # noqa: E402

__all__ = [
    "RBL_NAME", "RRD_NAME", "EntityData", "Telemetry", "TelemetryConfig", "TelemetryError",
    "ViewerProcess", "add_telemetry_arguments", "check_loopback_url", "describe_rrd", "find_rrd",
    "free_port", "open_telemetry", "optimize_rrd", "read_rrd", "readable_copy", "recover_rrd",
    "rrd_stores", "start_viewer", "telemetry_config_from_args", "telemetry_from_args",
    "write_study_rrd",
]
