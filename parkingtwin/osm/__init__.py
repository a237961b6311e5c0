"""Map readers: OSM XML through declared tag profiles into a metric, aligned :class:`FloorPlan`."""

from .floorplan import FloorPlan, Marking, ParkingSpace, build_floorplan, read_floorplan
from .profiles import PROFILES, TagProfile, detect_profile, get_profile
from .xml import RawMap, read_osm_xml

__all__ = ["FloorPlan", "Marking", "ParkingSpace", "build_floorplan", "read_floorplan", "PROFILES", "TagProfile",
           "detect_profile", "get_profile", "RawMap", "read_osm_xml"]
