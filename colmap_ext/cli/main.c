/* `seathru <command> --option value ...`, COLMAP's command-line conventions. */
#include <stdio.h>
#include <string.h>

#include "core/st_cpu.h"
#include "st_commands.h"

static void usage(void) {
  printf("seathru: SeaThru-NeRF for COLMAP workspaces\n\nUsage: seathru <command> [options]\n\nCommands:\n");
  for (const st_command *c = st_commands; c->name; c++) printf("  %-18s %s\n", c->name, c->help);
  printf("\n`seathru <command> --help` lists a command's options.\n");
}

int main(int argc, char **argv) {
  if (argc < 2 || !strcmp(argv[1], "-h") || !strcmp(argv[1], "--help") || !strcmp(argv[1], "help")) {
    usage();
    return argc < 2 ? 1 : 0;
  }
  if (!strcmp(argv[1], "--version") || !strcmp(argv[1], "version")) {
    printf("seathru 0.1.0 (SIMD: %s, CPU: %s)\n", st_simd_name(st_cpu_simd_level()), st_cpu_model_name());
    return 0;
  }
  for (const st_command *c = st_commands; c->name; c++)
    if (!strcmp(c->name, argv[1])) return c->run(argc - 1, argv + 1);
  fprintf(stderr, "seathru: unknown command '%s'\n\n", argv[1]);
  usage();
  return 2;
}
