/* MPS2 with the AN386 FPGA image (Cortex-M4F), as QEMU's `mps2-an386`
   maps it: code in ZBT SSRAM1 (4 MiB at 0), data in ZBT SSRAM2&3 (4 MiB at
   0x2000_0000). The real board's sizes; the wrist module's budgets (512 KiB
   flash, 128 KiB RAM) are checked by scripts/board.sh on the linked ELF. */
MEMORY
{
  FLASH : ORIGIN = 0x00000000, LENGTH = 4M
  RAM   : ORIGIN = 0x20000000, LENGTH = 4M
}
