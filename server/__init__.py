"""myohand's server: FastAPI app, websockets, viser scene and the ``myohand`` CLI."""
