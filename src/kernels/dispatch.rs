//! Run-time choice of instruction set. A kernel written once as a plain loop is compiled three
//! times, for AVX-512, AVX2 + FMA and baseline x86-64, and [`dispatched!`] runs the widest the CPU
//! has. Tests run each kernel under every set the machine has ([`with_isa`]), not only the widest.

/// The instruction sets a dispatched kernel is compiled for, narrowest first.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub(crate) enum Isa {
    Baseline,
    Avx2Fma,
    Avx512,
}

impl Isa {
    pub(crate) const ALL: [Isa; 3] = [Isa::Baseline, Isa::Avx2Fma, Isa::Avx512];

    /// Whether this CPU runs code compiled for `self`.
    pub(crate) fn supported(self) -> bool {
        match self {
            Isa::Baseline => true,
            #[cfg(target_arch = "x86_64")]
            Isa::Avx2Fma => is_x86_feature_detected!("avx2") && is_x86_feature_detected!("fma"),
            #[cfg(target_arch = "x86_64")]
            Isa::Avx512 => is_x86_feature_detected!("avx512f"),
            #[cfg(not(target_arch = "x86_64"))]
            _ => false,
        }
    }

    /// The widest set this CPU runs (each check is a cached atomic load).
    pub(crate) fn widest() -> Isa {
        Isa::ALL.into_iter().rev().find(|isa| isa.supported()).unwrap_or(Isa::Baseline)
    }

    /// Every set this CPU runs, narrowest first.
    #[cfg(test)]
    pub(crate) fn available() -> Vec<Isa> {
        Isa::ALL.into_iter().filter(|isa| isa.supported()).collect()
    }
}

#[cfg(test)]
thread_local! {
    static FORCED: std::cell::Cell<Option<Isa>> = const { std::cell::Cell::new(None) };
}

/// The set a dispatched kernel runs on this thread now: the widest, unless a test forced one.
#[inline]
pub(crate) fn selected() -> Isa {
    #[cfg(test)]
    if let Some(isa) = FORCED.with(|forced| forced.get()) {
        return isa;
    }
    Isa::widest()
}

/// Runs `f` with every dispatched kernel on this thread compiled for `isa` (kernels that other
/// threads run, rayon's included, are not affected).
#[cfg(test)]
pub(crate) fn with_isa<T>(isa: Isa, f: impl FnOnce() -> T) -> T {
    assert!(isa.supported(), "this CPU lacks {isa:?}");
    let previous = FORCED.with(|forced| forced.replace(Some(isa)));
    let out = f();
    FORCED.with(|forced| forced.set(previous));
    out
}

/// Defines `fn $name` whose body is compiled for AVX-512, for AVX2 + FMA and for baseline
/// x86-64, and which runs the one [`selected`] names. The body should be a plain loop LLVM can
/// vectorise (no branches, independent lanes in reductions); `#[inline(always)]` helpers it
/// calls are compiled with the same features.
macro_rules! dispatched {
    ($(#[$meta:meta])* $vis:vis fn $name:ident($($arg:ident: $ty:ty),* $(,)?) $(-> $ret:ty)? $body:block) => {
        $(#[$meta])*
        $vis fn $name($($arg: $ty),*) $(-> $ret)? {
            #[inline(always)]
            fn portable($($arg: $ty),*) $(-> $ret)? $body
            match $crate::kernels::dispatch::selected() {
                #[cfg(target_arch = "x86_64")]
                $crate::kernels::dispatch::Isa::Avx512 => {
                    #[target_feature(enable = "avx512f")]
                    fn avx512($($arg: $ty),*) $(-> $ret)? {
                        portable($($arg),*)
                    }
                    // SAFETY: `selected` names only sets the CPU has.
                    unsafe { avx512($($arg),*) }
                }
                #[cfg(target_arch = "x86_64")]
                $crate::kernels::dispatch::Isa::Avx2Fma => {
                    #[target_feature(enable = "avx2,fma")]
                    fn avx2($($arg: $ty),*) $(-> $ret)? {
                        portable($($arg),*)
                    }
                    // SAFETY: `selected` names only sets the CPU has.
                    unsafe { avx2($($arg),*) }
                }
                $crate::kernels::dispatch::Isa::Baseline => portable($($arg),*),
                #[cfg(not(target_arch = "x86_64"))]
                _ => portable($($arg),*),
            }
        }
    };
}
pub(crate) use dispatched;

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn a_forced_set_holds_on_its_thread_only_and_is_restored_after() {
        let widest = Isa::widest();
        assert_eq!(Isa::available()[0], Isa::Baseline);
        for isa in Isa::available() {
            with_isa(isa, || {
                assert_eq!(selected(), isa);
                assert_eq!(std::thread::spawn(selected).join().unwrap(), widest);
            });
        }
        assert_eq!(selected(), widest);
    }
}
