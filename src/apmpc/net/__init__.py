"""The loop over a real network: plant and controller as processes exchanging authenticated
UDP datagrams (``apmpc controller``, ``apmpc plant``, ``apmpc summarize``, ``apmpc loadgen``);
one controller process serves many plants, each with its own key if wanted."""

from ..loop.engine import ModelDrive
from .controller import ControllerProcess, ControllerStatus, fresh_strategy
from .log import EventLog, read_log, session_table, summarize
from .plant import AdapterDrive, PlantAdapter, PlantProcess, PlantStatus
from .secure import (
    MAX_DATAGRAM,
    Envelope,
    KeyRing,
    Opener,
    Rejected,
    Sealer,
    load_key,
    load_key_dir,
    new_key_file,
    parse_plant_id,
)
from .transport import Endpoint, open_endpoint, parse_address

__all__ = [
    "MAX_DATAGRAM", "AdapterDrive", "ControllerProcess", "ControllerStatus", "Endpoint",
    "Envelope", "EventLog", "KeyRing", "ModelDrive", "Opener", "PlantAdapter", "PlantProcess",
    "PlantStatus", "Rejected", "Sealer", "fresh_strategy", "load_key", "load_key_dir",
    "new_key_file", "open_endpoint", "parse_address", "parse_plant_id", "read_log",
    "session_table", "summarize",
]
