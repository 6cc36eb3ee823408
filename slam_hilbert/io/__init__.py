"""Log input and output: MCAP (ROS 2 and Foxglove), CARMEN, TUM trajectories, run outputs.

MCAP input is layered: ``mcap_records`` (records and messages of a file, damage-tolerant),
``mcap_index`` (topics and the small tracks), ``mcap_reader`` (the scan stream);
``mcap_writer`` writes the same layout.
"""

from .mcap_index import GROUND_TRUTH_TOPIC, WORLD_ATTACHMENT, LogIndex, index_log, read_world
from .mcap_reader import read_log
from .mcap_records import ReadStats, list_channels
from .mcap_writer import LogWriter

__all__ = [
    "GROUND_TRUTH_TOPIC",
    "WORLD_ATTACHMENT",
    "LogIndex",
    "LogWriter",
    "ReadStats",
    "index_log",
    "list_channels",
    "read_log",
    "read_world",
]
