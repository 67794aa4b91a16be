"""The built-in operator: a synthesised headset trace sent over a real WebSocket client."""
