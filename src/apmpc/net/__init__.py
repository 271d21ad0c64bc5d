"""The loop over a real network: plant and controller as two processes exchanging
authenticated UDP datagrams (``apmpc controller``, ``apmpc plant``, ``apmpc summarize``)."""

from .controller import ControllerProcess, ControllerStatus
from .log import EventLog, read_log, summarize
from .plant import AdapterDrive, ModelDrive, PlantAdapter, PlantProcess, PlantStatus
from .secure import MAX_DATAGRAM, Envelope, Opener, Rejected, Sealer, load_key, new_key_file
from .transport import Endpoint, open_endpoint, parse_address

__all__ = [
    "MAX_DATAGRAM", "AdapterDrive", "ControllerProcess", "ControllerStatus", "Endpoint",
    "Envelope", "EventLog", "ModelDrive", "Opener", "PlantAdapter", "PlantProcess",
    "PlantStatus", "Rejected", "Sealer", "load_key", "new_key_file", "open_endpoint",
    "parse_address", "read_log", "summarize",
]
