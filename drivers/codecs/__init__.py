"""Pure codecs: bytes or CAN frames in, typed frames (or counted rejections) out. No I/O.

One module per wire format; :mod:`drivers.codecs.registry` maps a config's ``codec = "..."`` to
its class. ``base`` holds the two codec shapes (byte stream, CAN), ``framing`` and ``nmea`` the
line framing and NMEA helpers the sentence codecs share.
"""
