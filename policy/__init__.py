"""The push-and-grasp decision layer (paper sections III-A to III-C). Built on chid and prnet."""
