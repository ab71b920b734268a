# The ENC3 firmware: MicroPython runs this at every boot (docs/firmware.md).
import board

_keeper = board.main()
