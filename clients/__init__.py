"""Python client library and command-line client for the EchoTrack service."""
