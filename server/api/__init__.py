"""The HTTP side: the app factory, the routers, the request checks (token, roles, the control
lock, TLS), the error replies and the e-stop port. Imports the jobs, the loop's port and below."""
