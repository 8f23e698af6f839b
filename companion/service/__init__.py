"""The bridge as a service: ``companion run``, its navigation core, health and systemd glue.

``run`` wires acquisition -> bridge -> MAVLink and the field log; ``bridge`` turns received
records into navigation solutions and health; ``nav`` is the navigation core (frames -> engine
steps -> solutions); ``sdnotify`` and ``signals`` are the systemd and signal plumbing.
"""
