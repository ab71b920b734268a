"""What every layer of armcal shares and that depends on nothing: the exception tree (:mod:`armcal.errors`).

``calibrate`` (the computation), ``daq`` (the I/O shell) and ``firmware_sim``
(the simulated board) all import it, and it imports none of them, so the
codec, the simulator and the store raise the project's errors without
importing the computation package.
"""
