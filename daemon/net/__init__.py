"""The link between plant and controller: the wire protocol, addresses, the plant's client, an in-process link."""
