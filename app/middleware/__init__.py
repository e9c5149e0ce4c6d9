"""Request plumbing around the routes: body and login limits, the peer address, sessions,
CSRF and roles, range-checked ids, error rendering, incident ids, security headers."""
