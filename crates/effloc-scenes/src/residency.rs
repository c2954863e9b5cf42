//! Which scenes stay in memory: the eviction policy, a pure function of the resident
//! scenes, so it is tested without models.
//!
//! Every scene's file is known; a scene is resident (its session built) from its first
//! request until it is evicted to make room for another under `--max-resident-bytes`.
//! The least recently used scene goes first; a scene with a request in flight (or a
//! load, which holds its bytes before it has a version) is never chosen.

/// One resident (or loading) scene, as the policy sees it.
#[derive(Debug, Clone, PartialEq, Eq)]
pub(crate) struct Resident {
    pub scene: String,
    /// What it counts against the cap.
    pub bytes: u64,
    /// When it was last used: any number that grows with time (a tick).
    pub last_used: u64,
    /// A request holds its version, or it is loading: not evictable now.
    pub in_use: bool,
}

#[derive(Debug, Clone, PartialEq, Eq, thiserror::Error)]
pub(crate) enum NoRoom {
    #[error("the scene needs {needed} bytes resident, more than --max-resident-bytes ({cap}) allows")]
    LargerThanCap { needed: u64, cap: u64 },
    #[error(
        "the resident scenes hold {held_in_use} of --max-resident-bytes ({cap}) in requests that are running; \
         this scene needs {needed} bytes; retry shortly"
    )]
    InUse { needed: u64, cap: u64, held_in_use: u64 },
}

/// The scenes to evict, least recently used first, so that `needed` more bytes fit
/// under `cap`; or why that cannot be done without evicting a scene in use.
pub(crate) fn make_room(resident: &[Resident], needed: u64, cap: u64) -> Result<Vec<String>, NoRoom> {
    if needed > cap {
        return Err(NoRoom::LargerThanCap { needed, cap });
    }
    let held: u64 = resident.iter().map(|r| r.bytes).sum();
    let mut over = (held + needed).saturating_sub(cap);
    if over == 0 {
        return Ok(Vec::new());
    }
    let mut idle: Vec<&Resident> = resident.iter().filter(|r| !r.in_use).collect();
    idle.sort_by(|a, b| a.last_used.cmp(&b.last_used).then_with(|| a.scene.cmp(&b.scene)));
    let mut victims = Vec::new();
    for r in idle {
        if over == 0 {
            break;
        }
        victims.push(r.scene.clone());
        over = over.saturating_sub(r.bytes);
    }
    if over > 0 {
        let held_in_use = resident.iter().filter(|r| r.in_use).map(|r| r.bytes).sum();
        return Err(NoRoom::InUse { needed, cap, held_in_use });
    }
    Ok(victims)
}

/// What a scene's file is expected to cost resident, known before the load (which is
/// when the room must be made): 1.6 x the file plus 8 MiB, rounded up to a MiB.
/// Measured per added scene (BENCHMARKS.md "What a scene costs"; fp32: the optimised
/// model's bytes, which are the weights, plus two sessions' graphs; INT8: one session
/// owning its weights, `engine::session_layout`): full EffLoc fp32 72 MiB for a 50 MiB
/// file (estimate 88; 58 without the lone-request session), the INT8 export 45 MiB for
/// 36 MiB (66), the compact INT8 25-26 MiB for 14 MiB (31), the tiny test model 8.6 MiB
/// for 1.5 MiB (10.4). Over, not under: the cap is a promise. (An INT8 version with
/// two sessions would break it: the compact export's would cost 63 MiB.) A version
/// optimised by its load holds more until it settles (its optimising session and the
/// optimised bytes its own sessions are built from; one version at a time builds
/// them): a transient the cap does not count, as it does not count loads, but for
/// start-up's versions that settle after it (`settles_after_start_up`).
pub fn expected_bytes(file_bytes: u64) -> u64 {
    (file_bytes.saturating_mul(8) / 5 + (8 << 20)).div_ceil(1 << 20) << 20
}

/// How many of start-up's loads (their costs in load order, every one admitted under
/// `cap`) may settle after the service is ready instead of beside the next loads. Until
/// it settles, a version first loaded holds its optimising session beside the optimised
/// bytes its own sessions are built from: measured 111-119 MiB at ready for a full
/// EffLoc fp32 version that holds 67-77 settled, so it is counted at twice its cost;
/// the first versions defer while that fits. Settling after readiness does not change
/// what a version answers (its optimising session answers as its own sessions, bit for
/// bit); it lets start-up's loads have both cores.
pub(crate) fn settles_after_start_up(costs: &[u64], cap: u64) -> usize {
    let mut held: u64 = costs.iter().sum();
    costs
        .iter()
        .take_while(|&&cost| {
            held = held.saturating_add(cost);
            held <= cap
        })
        .count()
}

#[cfg(test)]
mod tests {
    use super::*;

    fn r(scene: &str, bytes: u64, last_used: u64, in_use: bool) -> Resident {
        Resident { scene: scene.into(), bytes, last_used, in_use }
    }

    #[test]
    fn nothing_goes_while_the_new_scene_fits() {
        assert_eq!(make_room(&[r("a", 30, 1, false), r("b", 30, 2, false)], 40, 100), Ok(vec![]));
        assert_eq!(make_room(&[], 100, 100), Ok(vec![]), "exactly the cap fits");
    }

    #[test]
    fn the_least_recently_used_go_first_and_only_as_many_as_needed() {
        let resident = [r("a", 30, 5, false), r("b", 30, 1, false), r("c", 30, 3, false)];
        assert_eq!(make_room(&resident, 30, 100), Ok(vec!["b".to_string()]));
        assert_eq!(make_room(&resident, 60, 100), Ok(vec!["b".to_string(), "c".to_string()]));
        assert_eq!(make_room(&resident, 100, 100), Ok(vec!["b".to_string(), "c".to_string(), "a".to_string()]));
    }

    #[test]
    fn a_scene_in_use_is_never_chosen() {
        let resident = [r("old-but-busy", 50, 1, true), r("newer", 40, 2, false)];
        assert_eq!(make_room(&resident, 40, 100), Ok(vec!["newer".to_string()]));
        assert_eq!(make_room(&resident, 60, 100), Err(NoRoom::InUse { needed: 60, cap: 100, held_in_use: 50 }));
    }

    #[test]
    fn a_scene_larger_than_the_cap_is_refused_outright() {
        assert_eq!(make_room(&[], 101, 100), Err(NoRoom::LargerThanCap { needed: 101, cap: 100 }));
    }

    #[test]
    fn start_up_defers_settles_while_every_deferred_version_fits_twice() {
        assert_eq!(settles_after_start_up(&[10, 10, 10], 60), 3, "all of them, exactly at the cap");
        assert_eq!(settles_after_start_up(&[10, 10, 10], 59), 2);
        assert_eq!(settles_after_start_up(&[10, 10, 10], 30), 0, "a full cap settles every one as it loads");
        assert_eq!(settles_after_start_up(&[40, 10, 10], 70), 0, "in load order: the first does not fit twice");
        assert_eq!(settles_after_start_up(&[], 0), 0);
    }

    #[test]
    fn the_estimate_covers_what_was_measured_in_whole_mib() {
        assert_eq!(expected_bytes(52_332_775), 88 << 20); // the fp32 room (measured 72 MiB): 87.9 -> 88
        assert_eq!(expected_bytes(38_169_420), 67 << 20); // the INT8 room (measured 45 MiB)
        assert_eq!(expected_bytes(15_041_362), 31 << 20); // the compact INT8 room (measured 25-26 MiB)
        assert_eq!(expected_bytes(1_566_962), 11 << 20); // the tiny model (measured 8.6 MiB)
        assert_eq!(expected_bytes(0), 8 << 20);
    }
}
