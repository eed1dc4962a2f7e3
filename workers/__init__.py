"""Remote side: plain functions (and later the Ray tasks, actors and Tune trainables around them).

Thin: they compose sim + controllers + datasets. Never imports ``platform``.
"""
