"""The OPC UA gateway: a plant's DCS/PLC (OPC UA server) mapped onto the product's wire messages.

`config` (the bridge file), `mapping` (pure: OPC UA values → samples, commands → writes, the
command-age gate), `messages` (the bridge's own events and key expressions), `certs`
(application certificates), `bridge` (`apc bridge opcua`, the asyncua client process),
`bench` (`apc bridge bench`), `cli` (the `apc bridge` subcommand). asyncua is an optional
extra (`pip install .[opcua]`): only `bridge`, `certs`, `bench` and the emulator's OPC UA
server import it, and only when they run, so the core product never imports it.
"""
