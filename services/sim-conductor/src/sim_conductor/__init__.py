"""Simulation conductor: steps the highway-env world in lockstep and runs experiments."""
