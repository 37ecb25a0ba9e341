"""The pure XCP core: protocol, memory map, slave state machine, DAQ, A2L and DCM text. No bus, no clock, no I/O."""
