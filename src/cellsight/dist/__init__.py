"""Running jobs on more than one process or machine (Ray), with results identical to a local run."""
