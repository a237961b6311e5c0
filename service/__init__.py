"""The zenoh service: message codec, worker, robot publishers (datasets, ROS 2), watcher, dashboard gateway,
tileset viewer, router and the demo (``parkingtwin.service``). Imports run one way: service -> tiles -> core.
"""

__all__: list[str] = []
