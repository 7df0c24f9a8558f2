"""report.html of a SITL run: the same page as an experiment's (`sim_bridge.report.html`)."""
from sim_bridge.report.html import write_html, write_run_report

__all__ = ["write_html", "write_run_report"]
