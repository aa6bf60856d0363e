/* uml_xstate_shim: LD_PRELOAD ptrace() wrapper for linux.uml.
 *
 * UML saves and restores a guest process's FPU state with PTRACE_GETREGSET/SETREGSET of
 * NT_X86_XSTATE through a buffer of a size fixed when UML was built (2,696 bytes in Debian's
 * UML 6.1: legacy area, AVX, AVX-512, PKRU).  What the host kernel does with it depends on the
 * host CPU's XSTATE regset size:
 *   - host size <= UML's (e.g. 832 bytes on an AVX2-only CPU): the kernel truncates iov_len to
 *     its size and both calls work; no shim is needed, and the harness does not preload it;
 *   - host size >  UML's (e.g. 11,008 bytes with AVX-512 and AMX): GET returns a prefix, but
 *     SET rejects a short iovec with EFAULT and UML panics with "ptrace set fp regs failed,
 *     errno = 14".  tools/vcan/harness.py preloads this shim only in this case.
 *
 * Padding: for GET/SETREGSET of NT_X86_XSTATE whose iovec is shorter than the host's size
 * (measured once with a 64 KiB GET) and at least the legacy area + xsave header, the call is
 * made with a host-sized buffer kept per UML buffer address, copying UML's prefix in and out
 * (iov_len stays what UML asked for).  State beyond the prefix (AMX tiles) is kept from the last
 * GET on that address; a SET on an address never read puts those components into their init
 * state.  Every other call, including an iovec at least the host's size, passes straight
 * through, so the kernel's own truncation applies.
 *
 * Probe mode: with UML_XSTATE_SHIM_PROBE=FILE in the environment the shim writes the iov_len of
 * the first NT_X86_XSTATE GET/SETREGSET it sees to FILE (a decimal line), kills that tracee and
 * ends the process with _exit(0) without making the call.  UML makes that call in its start-up
 * checks, before the guest kernel boots, so the harness learns UML's buffer size in a fraction
 * of a second on any host.  (Newer UMLs first ask with a 2 MiB buffer and then use the size the
 * kernel reports; the harness reads that as "at least the host's size": no shim.)
 */
#define _GNU_SOURCE
#include <dlfcn.h>
#include <errno.h>
#include <fcntl.h>
#include <pthread.h>
#include <signal.h>
#include <stdarg.h>
#include <stdint.h>
#include <stdio.h>
#include <stdlib.h>
#include <string.h>
#include <unistd.h>
#include <sys/ptrace.h>
#include <sys/types.h>
#include <sys/uio.h>
#include <sys/wait.h>

#ifndef NT_X86_XSTATE
#define NT_X86_XSTATE 0x202
#endif
#ifndef PTRACE_GETREGSET
#define PTRACE_GETREGSET 0x4204
#endif
#ifndef PTRACE_SETREGSET
#define PTRACE_SETREGSET 0x4205
#endif

#define PROBE_BYTES (64 * 1024)   /* larger than any x86 XSAVE area to date */
#define XSTATE_BV_OFFSET 512      /* xsave header: first u64 is XSTATE_BV */
#define LEGACY_AND_HEADER 576     /* FXSAVE area (512) + xsave header (64) */
#define PROBE_ENV "UML_XSTATE_SHIM_PROBE"

typedef long (*ptrace_fn)(int, pid_t, void *, void *);

struct shadow {
    void *uml_buf;        /* UML's buffer address: the key */
    unsigned char *full;  /* host-sized copy */
    int valid;            /* full holds a GET result for this key */
};

static ptrace_fn real_ptrace;
static pthread_mutex_t lock = PTHREAD_MUTEX_INITIALIZER;
static size_t host_size;  /* kernel's XSTATE regset size, 0 until probed */
static struct shadow *table;
static size_t table_len, table_cap;

static ptrace_fn get_real(void)
{
    if (!real_ptrace)
        real_ptrace = (ptrace_fn)dlsym(RTLD_NEXT, "ptrace");
    return real_ptrace;
}

/* Ask the kernel how big its XSTATE regset is, using a buffer larger than any xsave area. */
static size_t probe_size(pid_t pid)
{
    unsigned char *tmp;
    struct iovec iov;
    long rc;

    if (host_size)
        return host_size;
    tmp = calloc(1, PROBE_BYTES);
    if (!tmp)
        return 0;
    iov.iov_base = tmp;
    iov.iov_len = PROBE_BYTES;
    rc = get_real()(PTRACE_GETREGSET, pid, (void *)(uintptr_t)NT_X86_XSTATE, &iov);
    if (rc == 0)
        host_size = iov.iov_len;
    free(tmp);
    return host_size;
}

/* Probe mode: record UML's iov_len in the file named by PROBE_ENV, kill the tracee, end here. */
static void record_and_exit(const char *path, pid_t pid, size_t len)
{
    char line[32];
    int fd, n;

    n = snprintf(line, sizeof(line), "%zu\n", len);
    fd = open(path, O_WRONLY | O_CREAT | O_TRUNC | O_CLOEXEC, 0644);
    if (fd < 0 || write(fd, line, (size_t)n) != n || close(fd) != 0)
        _exit(3);
    if (pid > 0 && kill(pid, SIGKILL) == 0)
        waitpid(pid, NULL, __WALL);
    _exit(0);
}

static struct shadow *find_shadow(void *uml_buf)
{
    size_t i;

    for (i = 0; i < table_len; i++)
        if (table[i].uml_buf == uml_buf)
            return &table[i];
    if (table_len == table_cap) {
        size_t cap = table_cap ? table_cap * 2 : 64;
        struct shadow *grown = realloc(table, cap * sizeof(*table));
        if (!grown)
            return NULL;
        table = grown;
        table_cap = cap;
    }
    table[table_len].uml_buf = uml_buf;
    table[table_len].full = calloc(1, host_size);
    table[table_len].valid = 0;
    if (!table[table_len].full)
        return NULL;
    return &table[table_len++];
}

/* Clear XSTATE_BV bits of components that lie wholly beyond UML's prefix (init state). */
static void init_tail_components(unsigned char *full, size_t prefix)
{
    uint64_t bv;
    unsigned int bit, eax, ebx, ecx, edx;

    if (host_size < LEGACY_AND_HEADER)
        return;
    memcpy(&bv, full + XSTATE_BV_OFFSET, sizeof(bv));
    for (bit = 2; bit < 64; bit++) {
        if (!(bv & (1ULL << bit)))
            continue;
        __asm__ volatile("cpuid" : "=a"(eax), "=b"(ebx), "=c"(ecx), "=d"(edx) : "a"(0xD), "c"(bit));
        if (eax != 0 && (size_t)ebx + eax > prefix)
            bv &= ~(1ULL << bit);
    }
    memcpy(full + XSTATE_BV_OFFSET, &bv, sizeof(bv));
}

static long xstate_regset(int request, pid_t pid, struct iovec *uml_iov)
{
    struct shadow *sh;
    struct iovec iov;
    size_t prefix = uml_iov->iov_len;
    long rc;

    sh = find_shadow(uml_iov->iov_base);
    if (!sh) {
        errno = ENOMEM;
        return -1;
    }
    iov.iov_base = sh->full;
    iov.iov_len = host_size;
    if (request == PTRACE_GETREGSET) {
        rc = get_real()(PTRACE_GETREGSET, pid, (void *)(uintptr_t)NT_X86_XSTATE, &iov);
        if (rc == 0) {
            sh->valid = 1;
            memcpy(uml_iov->iov_base, sh->full, prefix);
            /* uml_iov->iov_len stays at prefix: UML sees exactly what it asked for */
        }
        return rc;
    }
    memcpy(sh->full, uml_iov->iov_base, prefix);
    if (!sh->valid) {
        memset(sh->full + prefix, 0, host_size - prefix);
        init_tail_components(sh->full, prefix);
    }
    return get_real()(PTRACE_SETREGSET, pid, (void *)(uintptr_t)NT_X86_XSTATE, &iov);
}

long ptrace(enum __ptrace_request request, ...)
{
    va_list ap;
    pid_t pid;
    void *addr, *data;
    long rc;

    va_start(ap, request);
    pid = va_arg(ap, pid_t);
    addr = va_arg(ap, void *);
    data = va_arg(ap, void *);
    va_end(ap);

    if (!get_real()) {
        errno = ENOSYS;
        return -1;
    }
    if ((request == PTRACE_GETREGSET || request == PTRACE_SETREGSET) &&
        (uintptr_t)addr == NT_X86_XSTATE && data != NULL) {
        struct iovec *uml_iov = data;
        const char *probe_file = getenv(PROBE_ENV);
        if (probe_file && *probe_file)
            record_and_exit(probe_file, pid, uml_iov->iov_len);
        pthread_mutex_lock(&lock);
        if (probe_size(pid) > uml_iov->iov_len && uml_iov->iov_len >= LEGACY_AND_HEADER) {
            rc = xstate_regset(request, pid, uml_iov);
            pthread_mutex_unlock(&lock);
            return rc;
        }
        pthread_mutex_unlock(&lock);
    }
    /* PEEK* requests return data through the result; glibc's wrapper handles that for us. */
    return get_real()(request, pid, addr, data);
}
