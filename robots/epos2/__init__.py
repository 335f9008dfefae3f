"""Maxon EPOS2 motor controllers: MAXON SERIAL V2 codec, CiA 402 object dictionary and
state machine, an emulator (first-order motor + encoder) and one driver API over the
serial and CANopen back ends."""
