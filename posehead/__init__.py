"""posehead: a YOLOPose-like multi-object 6D pose model built from attnops operators."""

__all__: list[str] = []
