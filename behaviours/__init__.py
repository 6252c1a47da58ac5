"""Robot behaviours: the action scales of the provider tasks and the receiver behaviours."""
