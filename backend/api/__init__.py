"""The HTTP API: request/response schemas, dependencies and thin routers."""
