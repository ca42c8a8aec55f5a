"""powerbeam controller: controllers, the in-process loop, the controller service and the CLI."""
