/* uml_xstate_shim: LD_PRELOAD library for linux.uml on hosts whose XSTATE regset is larger than
 * the fixed buffer UML passes (AVX-512/AMX CPUs), which otherwise panic with
 * "ptrace set fp regs failed, errno = 14" (DESIGN.md section 11).
 *
 * The host kernel rejects PTRACE_SETREGSET(NT_X86_XSTATE) whose iov_len differs from its regset
 * size with EFAULT.  We wrap ptrace(): for GET/SETREGSET of NT_X86_XSTATE with a short iovec we
 * use a full-size buffer kept per UML buffer address, copying UML's prefix in and out.  State
 * beyond UML's prefix (AMX tiles) is kept from the last GET on that address; a SET on an address
 * never read puts those components into their init state.  Where the sizes already match (or
 * the regset is not XSTATE) every call passes straight through.
 */
#define _GNU_SOURCE
#include <dlfcn.h>
#include <errno.h>
#include <pthread.h>
#include <stdarg.h>
#include <stdint.h>
#include <stdlib.h>
#include <string.h>
#include <sys/ptrace.h>
#include <sys/types.h>
#include <sys/uio.h>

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
