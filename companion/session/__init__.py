"""Sessions: the recorded-session format, acquisition and field recording, replay, play, inspect.

A session directory holds every raw chunk and CAN frame exactly as received, with its host time
(``format``). ``record`` and the service write one through the acquisition loop; ``replay`` and
``inspect`` read one back through the same loop and the very drivers; ``play`` writes one back
onto real transports with its original timing.
"""
