"""sectormap data in Foxglove: MCAP export of a recording (:mod:`.export`) and a live
Foxglove WebSocket bridge of a map stream (:mod:`.bridge`), both built from the same
messages (:mod:`.messages`; topics, schemas, frames and units: ``docs/foxglove.md``).

Needs the ``foxglove`` extra (``pip install 'sectormap[foxglove]'``: foxglove-sdk).
"""
