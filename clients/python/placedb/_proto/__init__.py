"""Generated protobuf and gRPC stubs of ``placedb.v1`` (``proto/placedb/v1/*.proto``).

Do not edit the ``*_pb2*`` files here: ``clients/python/gen_stubs.py`` regenerates them,
and ``gen_stubs.py --check`` (run by ``scripts/test-python``) fails when they differ
from what the proto produces.
"""
