"""shakecam: structural displacement from low-cost cameras in shake-table tests.

The library: plain functions and small dataclasses; it never imports Prefect or DVC.
"""

__version__ = "0.1.0"
