"""Models of real vehicles, in numpy and without I/O: how an autopilot follows targets
(``response.py``: a delay, a velocity loop and a position loop per axis, identified on
real flights; ``drift.py``: its velocity estimate's drift), the command path that flies
them (``command.py``), fitting a response from a flight (``identification.py``), and the
paper's law flown through them offline (``simulate.py``)."""
