//! `set_threads` in a process of its own (it writes the environment, which must not race
//! with other tests reading it): it fixes the pool size and accepts a repeat of the same size.

#[test]
fn set_threads_fixes_the_pool_and_rejects_a_different_size() {
    nn::set_threads(3).expect("first call builds the pool");
    assert_eq!(nn::threads(), 3);
    assert_eq!(std::env::var("RAYON_NUM_THREADS").as_deref(), Ok("3"));
    assert!(nn::set_threads(3).is_ok(), "same size again is fine");
    assert!(matches!(
        nn::set_threads(2),
        Err(nn::NnError::ThreadPool { requested: 2, .. })
    ));
}
