"""The zenoh service: message codec, worker, robot publisher, tile server and watchers (parkingtwin.service).

Nothing is served yet: the live service is its own issue. Imports run one way: service -> tiles -> core.
"""

__all__: list[str] = []
