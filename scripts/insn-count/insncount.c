/*
 * QEMU TCG plugin: counts the guest instructions a program executes, per thread (vCPU), and
 * prints at exit "insns: N" for the main thread (vCPU 0) and "insns_all: M" for all threads, on
 * stderr or into the file given as `out=PATH`.
 *
 * Each translation block gets a callback that adds its instruction count to the counter of the
 * vCPU executing it. In user-mode emulation a block only ends early on a signal, so this is the
 * number of guest instructions executed, independent of host speed and load. Counters are per
 * vCPU (each written by its own thread), so no update is lost; the main thread's count is the
 * one that repeats exactly when worker threads (whose scheduling varies) come and go.
 *
 * Built by scripts/insn-count-aarch64 against qemu-plugin.h of the installed qemu-user's own
 * Debian source package (the plugin API must match the emulator's version).
 */
#include <inttypes.h>
#include <stdint.h>
#include <stdio.h>
#include <string.h>

#include <qemu-plugin.h>

QEMU_PLUGIN_EXPORT int qemu_plugin_version = QEMU_PLUGIN_VERSION;

#define MAX_VCPUS 1024

static uint64_t counts[MAX_VCPUS];
static char out_path[4096];

static void on_tb_exec(unsigned int vcpu, void *n_insns)
{
    counts[vcpu % MAX_VCPUS] += (uintptr_t)n_insns;
}

static void on_tb_translate(qemu_plugin_id_t id, struct qemu_plugin_tb *tb)
{
    uintptr_t n = qemu_plugin_tb_n_insns(tb);
    qemu_plugin_register_vcpu_tb_exec_cb(tb, on_tb_exec, QEMU_PLUGIN_CB_NO_REGS, (void *)n);
}

static void on_exit(qemu_plugin_id_t id, void *p)
{
    uint64_t all = 0;
    for (int i = 0; i < MAX_VCPUS; i++) {
        all += counts[i];
    }
    FILE *f = out_path[0] ? fopen(out_path, "w") : stderr;
    if (!f) {
        fprintf(stderr, "insncount: cannot write %s\n", out_path);
        return;
    }
    fprintf(f, "insns: %" PRIu64 "\ninsns_all: %" PRIu64 "\n", counts[0], all);
    if (f != stderr) {
        fclose(f);
    }
}

QEMU_PLUGIN_EXPORT int qemu_plugin_install(qemu_plugin_id_t id, const qemu_info_t *info,
                                           int argc, char **argv)
{
    for (int i = 0; i < argc; i++) {
        if (strncmp(argv[i], "out=", 4) == 0 && strlen(argv[i] + 4) < sizeof(out_path)) {
            strcpy(out_path, argv[i] + 4);
        } else {
            fprintf(stderr, "insncount: unknown argument %s (expected out=PATH)\n", argv[i]);
            return -1;
        }
    }
    qemu_plugin_register_vcpu_tb_trans_cb(id, on_tb_translate);
    qemu_plugin_register_atexit_cb(id, on_exit, NULL);
    return 0;
}
