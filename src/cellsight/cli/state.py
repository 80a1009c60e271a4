"""Global CLI flags shared by the command modules."""

VERBOSE = False
QUIET = False
