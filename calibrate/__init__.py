"""Pure computation: the arm's kinematic model and its identification.

Numpy arrays in, numpy arrays and frozen dataclasses out.  Nothing here
touches a serial port, a database, a socket or a thread.
"""
