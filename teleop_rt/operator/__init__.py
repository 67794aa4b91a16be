"""The operator link: the headset's WebSocket protocol(s), parsed into :class:`OperatorSample`."""
