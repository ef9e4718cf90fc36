"""Where the independent runs of a sweep or a Monte Carlo execute."""

BACKENDS = ("local", "ray")
"""``local``: processes of this machine (a ``ProcessPoolExecutor``); ``ray``: Ray tasks on a local instance or a
cluster's address."""

__all__ = ["BACKENDS"]
