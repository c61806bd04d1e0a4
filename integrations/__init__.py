"""Adapters to outside systems (simulators, logs, policy zoos), behind optional extras.

The core package never imports this subpackage.
"""
