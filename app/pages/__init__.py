"""HTML routes, one module per area: login, operator panel, units and runs, admin."""
