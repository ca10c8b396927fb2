//! Vector extensions chosen at run time. The kernels are compiled for the
//! build's target features (AVX2 + FMA on the desktop build, see
//! `.cargo/config.toml`); a kernel that also has a wider form asks [`active`]
//! which one to run. Detection is CPUID and XGETBV through `core::arch` (no
//! `std`), once; [`limit`] caps the choice, for benchmarks that time both forms
//! in one run and for reproducing a narrower machine. Every form computes the
//! same bits: the choice changes speed only.
//!
//! Kernels with a wider form (AVX-512F, in builds with FMA, whose fused
//! arithmetic they repeat): the dense layer product and the weight gradient
//! of [`crate::nn::kernels`] (also under the sparse first layer), the hash
//! grid's forward with and without its Jacobian and its backward
//! ([`crate::encoding::hashgrid::HashGrid`]), and the codebook's
//! nearest-code search ([`crate::encoding::Codebook::forward`]).

use core::sync::atomic::{AtomicU8, Ordering};

/// A kernel form, narrowest first.
#[derive(Clone, Copy, Debug, PartialEq, Eq, PartialOrd, Ord)]
#[cfg_attr(feature = "defmt", derive(defmt::Format))]
pub enum Isa {
    /// The build's own target features (8-lane `wide` vectors, or scalar).
    Build,
    /// AVX-512F, with the operating system saving the 512-bit registers.
    Avx512,
}

impl Isa {
    /// Its name in reports.
    #[must_use]
    pub const fn name(self) -> &'static str {
        match self {
            Isa::Build => "build target",
            Isa::Avx512 => "avx512f",
        }
    }

    const fn code(self) -> u8 {
        match self {
            Isa::Build => 1,
            Isa::Avx512 => 2,
        }
    }

    const fn from_code(c: u8) -> Self {
        if c >= 2 {
            Isa::Avx512
        } else {
            Isa::Build
        }
    }
}

/// 0: not probed yet; otherwise an [`Isa::code`].
static DETECTED: AtomicU8 = AtomicU8::new(0);
/// The cap [`limit`] set (the widest form by default).
static LIMIT: AtomicU8 = AtomicU8::new(Isa::Avx512.code());

/// The widest form this processor and operating system run ([`Isa::Build`]
/// in a build without FMA, which has no wider forms).
#[must_use]
pub fn detected() -> Isa {
    let c = DETECTED.load(Ordering::Relaxed);
    if c != 0 {
        return Isa::from_code(c);
    }
    let isa = probe();
    DETECTED.store(isa.code(), Ordering::Relaxed);
    isa
}

/// The form the kernels run: [`detected`], at most [`limit`]'s cap.
#[must_use]
pub fn active() -> Isa {
    detected().min(Isa::from_code(LIMIT.load(Ordering::Relaxed)))
}

/// Caps [`active`] at `max` for the whole process (`Isa::Avx512`: no cap).
pub fn limit(max: Isa) {
    LIMIT.store(max.code(), Ordering::Relaxed);
}

#[cfg(all(target_arch = "x86_64", target_feature = "fma"))]
#[allow(unsafe_code)]
fn probe() -> Isa {
    use core::arch::x86_64::{__cpuid, __cpuid_count, _xgetbv};
    // CPUID is on every x86-64 processor; newer compilers call it safe, older
    // ones unsafe.
    // SAFETY: CPUID has no preconditions on x86-64.
    #[allow(unused_unsafe)]
    let (max_leaf, leaf1) = unsafe { (__cpuid(0).eax, __cpuid(1)) };
    const OSXSAVE: u32 = 1 << 27;
    if max_leaf < 7 || leaf1.ecx & OSXSAVE == 0 {
        return Isa::Build;
    }
    // SAFETY: OSXSAVE (CPUID.1:ECX bit 27) says the OS enabled XGETBV.
    let xcr0 = unsafe { _xgetbv(0) };
    // SSE, AVX, opmask, ZMM0-15 upper halves and ZMM16-31 state saved by the OS.
    const ZMM_STATE: u64 = 0b1110_0110;
    // SAFETY: leaf 7 exists (max_leaf >= 7).
    #[allow(unused_unsafe)]
    let leaf7 = unsafe { __cpuid_count(7, 0) };
    const AVX512F: u32 = 1 << 16;
    if xcr0 & ZMM_STATE == ZMM_STATE && leaf7.ebx & AVX512F != 0 {
        Isa::Avx512
    } else {
        Isa::Build
    }
}

#[cfg(not(all(target_arch = "x86_64", target_feature = "fma")))]
fn probe() -> Isa {
    Isa::Build
}
