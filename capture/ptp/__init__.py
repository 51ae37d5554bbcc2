"""Sans-IO PTP (ISO 15740 / PIMA 15740) core: codes, codec, transaction state machine,
vendor extensions (Canon EOS, Nikon). No module here does I/O; transports live in
:mod:`capture.transport`."""
