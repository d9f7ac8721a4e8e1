"""Policy files into a `PolicyFile`, one module per format, never running code from them."""
