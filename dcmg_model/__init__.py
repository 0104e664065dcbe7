"""dcmg_model: parameters, network, operating point, nonlinear model and simulation.

No Zenoh and no cvxpy here: the co-design (`codesign`) and the services
(`services`) depend on this package, never the reverse.
"""

from .schema import (DG, DGLeaveEvent, DGTripEvent, Event, Grid, GridError, Line, LineEvent, Load,
                     LoadEvent, Position, Scenario, validate_grid, validate_scenario)

__all__ = ["DG", "DGLeaveEvent", "DGTripEvent", "Event", "Grid", "GridError", "Line", "LineEvent", "Load",
           "LoadEvent", "Position", "Scenario", "validate_grid", "validate_scenario"]
