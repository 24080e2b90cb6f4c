"""One router per resource; ``service/app.py`` wires them."""
