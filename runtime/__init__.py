"""The real-time runtime shared by the station processes: transport, deadline loop, station scaffold.

Process machinery lives here rather than in ``common`` (which holds no process loops): both stations,
the router and the emergency-stop command use it, and none of it knows any physics.
"""
