"""Certificates that the loop stays inside its limits for ever, one module per method;
`methods.METHODS` is the one registry every command, plot and help text reads."""
