//! The process's heap, set up before any thread starts: freed memory kept for reuse, and the
//! heap in transparent huge pages where the kernel gives them only on request. The binary calls
//! both first; `cargo bench --bench conv` includes this file to measure as the binary runs.

/// Keeps freed memory in the heap for the next allocation. Tensors of tens to hundreds of
/// megabytes are allocated and freed many times a step; glibc serves those above its mmap
/// threshold with fresh mappings and returns them to the kernel when freed, so every step would
/// fault their pages in again. Raising the threshold and never trimming the heap costs a few
/// percent of peak memory (docs/performance.md, "The heap").
///
/// Every thread allocates from that one heap: the forward pass runs on rayon's threads
/// (`backend::on_worker_thread`), and a thread's own glibc arena (heaps of at most 64 MB) maps
/// larger blocks afresh whatever the threshold. Call it before any thread starts.
pub fn keep_freed_memory() {
    #[cfg(all(target_os = "linux", target_env = "gnu"))]
    // SAFETY: mallopt takes plain integers and only changes allocator parameters; glibc
    // serialises it against allocations, so calling it at any time is sound.
    unsafe {
        libc::mallopt(libc::M_MMAP_THRESHOLD, 1 << 30);
        libc::mallopt(libc::M_TRIM_THRESHOLD, i32::MAX);
        libc::mallopt(libc::M_TOP_PAD, 64 << 20);
        libc::mallopt(libc::M_ARENA_MAX, 1);
    }
}

/// The glibc tunable (2.35 on) that, at 1, has malloc mark its heap for transparent huge pages.
#[cfg(all(target_os = "linux", target_env = "gnu"))]
const HUGE_PAGE_TUNABLE: &str = "glibc.malloc.hugetlb";

/// Runs this program again with its heap in transparent huge pages, where the kernel gives
/// them only to memory marked for them (`madvise` in /sys/kernel/mm/transparent_hugepage/
/// enabled) and the caller's GLIBC_TUNABLES does not choose otherwise: the weights (over
/// 400 MB, most of them read once a pass from memory) then cost one TLB entry every 2 MB,
/// not every 4 KB, and the page faults of a run fall to a handful (docs/performance.md, "The
/// heap"). glibc reads its tunables only as a program starts, hence the `exec`; where it fails
/// (no /proc/self/exe, a sandbox), the program goes on with the pages it has. Call it first,
/// before any thread starts.
pub fn heap_in_huge_pages() {
    #[cfg(all(target_os = "linux", target_env = "gnu"))]
    {
        use std::os::unix::process::CommandExt;
        let mode = std::fs::read_to_string("/sys/kernel/mm/transparent_hugepage/enabled");
        // Tunables that are not UTF-8 are the caller's to keep as they are.
        let tunables = match std::env::var("GLIBC_TUNABLES") {
            Ok(tunables) => Some(tunables),
            Err(std::env::VarError::NotPresent) => None,
            Err(std::env::VarError::NotUnicode(_)) => return,
        };
        let Some(tunables) =
            tunables_for_huge_pages(tunables.as_deref(), &mode.unwrap_or_default())
        else {
            return;
        };
        let (Ok(program), mut args) = (std::env::current_exe(), std::env::args_os()) else {
            return;
        };
        let mut again = std::process::Command::new(program);
        if let Some(name) = args.next() {
            again.arg0(name);
        }
        // Returns only where the program could not be run again.
        let _ = again.args(args).env("GLIBC_TUNABLES", tunables).exec();
    }
}

/// The GLIBC_TUNABLES to run again with for a heap in huge pages, given the current ones and
/// the kernel's transparent-huge-page mode (the text of its `enabled` file, the mode in
/// brackets); `None` where running again would change nothing: huge pages always or never
/// given, or the tunable already chosen.
#[cfg(all(target_os = "linux", target_env = "gnu"))]
fn tunables_for_huge_pages(tunables: Option<&str>, mode: &str) -> Option<String> {
    let named = |t: &str| t.split('=').next() == Some(HUGE_PAGE_TUNABLE);
    let chosen = tunables.is_some_and(|t| t.split(':').any(named));
    if chosen || !mode.contains("[madvise]") {
        return None;
    }
    Some(match tunables {
        Some(t) if !t.is_empty() => format!("{t}:{HUGE_PAGE_TUNABLE}=1"),
        _ => format!("{HUGE_PAGE_TUNABLE}=1"),
    })
}

#[cfg(all(test, target_os = "linux", target_env = "gnu"))]
mod tests {
    #[test]
    fn the_heap_is_given_huge_pages_only_where_that_changes_something() {
        let madvise = "always [madvise] never\n";
        let tunables = |t, mode| super::tunables_for_huge_pages(t, mode);
        assert_eq!(
            tunables(None, madvise).as_deref(),
            Some("glibc.malloc.hugetlb=1")
        );
        assert_eq!(
            tunables(Some(""), madvise).as_deref(),
            Some("glibc.malloc.hugetlb=1")
        );
        // The caller's own tunables are kept, and its choice of this one stands.
        assert_eq!(
            tunables(Some("glibc.malloc.arena_max=2"), madvise).as_deref(),
            Some("glibc.malloc.arena_max=2:glibc.malloc.hugetlb=1")
        );
        assert_eq!(tunables(Some("glibc.malloc.hugetlb=0"), madvise), None);
        assert_eq!(tunables(Some("a=1:glibc.malloc.hugetlb=2"), madvise), None);
        // Huge pages for all memory, for none, or no such file: nothing to ask for.
        assert_eq!(tunables(None, "[always] madvise never"), None);
        assert_eq!(tunables(None, "always madvise [never]"), None);
        assert_eq!(tunables(None, ""), None);
    }
}
