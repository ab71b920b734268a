"""The station in a browser (``armcal web``): a live plate map to capture from, and the lab's view.

An ASGI app (Starlette, served by uvicorn) that is a client of the daemon
(:class:`daq.service.ipc.DaemonClient`: the daemon stays the only owner of
the board and the only writer of poses) and reads the station's database for
history.  Every page action is a JSON request of the documented API
(docs/web.md).

    security.py  the token gate: a token on every request (cookie, header for
                 anything that changes state); 401 and nothing else
    grants.py    each person's token (armcal web grant), kept hashed; the login
                 every web action records
    guard.py     the server's bounds: connections, time-outs, body, Host, errors
    live.py      the daemon's reading stream followed on a thread, each event
                 encoded once and handed to every open page (Server-Sent Events)
    api.py       the JSON API: station, status, poses, plan, calibrations, trend,
                 certificate, capture, cancel
    app.py       the Starlette app: routes, static files, headers
    server.py    bind (127.0.0.1 unless told), print the URL, run uvicorn
    static/      the page: HTML, JS and CSS written by hand, shipped in the package

Nothing else imports this package but the command line (``daq/cli/web_cmd.py``).
"""
