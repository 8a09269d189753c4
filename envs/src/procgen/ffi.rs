//! The only module with `unsafe` code: loading procgen's `libenv.so` and driving the gym3
//! libenv C API v1 (SPEC.md §6.3).
//!
//! Two safe types come out of it. [`Library`] is the loaded `.so` with its entry points, kept
//! loaded for the rest of the process. [`Env`] is one `libenv_env` stepping `num_envs` games,
//! together with the buffers libenv writes into.
//!
//! Soundness rests on four facts about the library:
//! - The C declarations below match gym3's `libenv.h` v1 (checked with `libenv_version() == 1`).
//! - The buffer layout matches the spaces libenv reports. [`Env::new`] checks the spaces against
//!   the one layout it allocates for, and refuses anything else.
//! - Every action is in the declared range; [`Env::act`] checks each one.
//! - libenv writes to the buffers only inside `libenv_set_buffers`, `libenv_act` and
//!   `libenv_observe` (or on its own stepping threads between `act` and the next `observe`, when
//!   `num_threads > 0`). Every such call takes `&mut Env` and ends with `libenv_observe`, which
//!   waits for those threads. So no Rust borrow of a buffer is ever live while libenv writes.
//!
//! libenv reports bad options with `fassert`/`fatal`, which abort the process. The options module
//! validates everything libenv would reject before a call gets here.

use std::ffi::{c_char, c_int, c_void};
use std::mem::ManuallyDrop;
use std::path::{Path, PathBuf};
use std::ptr::NonNull;
use std::sync::Arc;

use libloading::os::unix::{Library as DlLibrary, RTLD_LOCAL, RTLD_NOW};

use super::spaces::{Dtype, ScalarType, Spaces, TensorType, Value};
use crate::EnvError;

/// glibc's `RTLD_DEEPBIND` (`<dlfcn.h>`): the library resolves its own symbols first, as gym3 opens
/// it. It keeps the statically linked Qt from binding to a Qt the host process may have loaded.
const RTLD_DEEPBIND: c_int = 0x0008;

const LIBENV_VERSION: c_int = 1;
const MAX_NAME_LEN: usize = 128;
const MAX_NDIM: usize = 16;

const DTYPE_UINT8: c_int = 1;
const DTYPE_INT32: c_int = 2;
const DTYPE_FLOAT32: c_int = 3;
const SCALAR_TYPE_REAL: c_int = 1;
const SCALAR_TYPE_DISCRETE: c_int = 2;
const SPACE_OBSERVATION: c_int = 1;
const SPACE_ACTION: c_int = 2;
const SPACE_INFO: c_int = 3;

/// Bytes in one 64×64 RGB observation.
pub const OBS_BYTES: usize = 64 * 64 * 3;

// ----- C declarations (gym3 libenv.h v1) -----

#[repr(C)]
#[derive(Clone, Copy)]
union RawValue {
    uint8: u8,
    int32: i32,
    float32: f32,
}

#[repr(C)]
#[derive(Clone, Copy)]
struct RawTensorType {
    name: [c_char; MAX_NAME_LEN],
    scalar_type: c_int,
    dtype: c_int,
    shape: [c_int; MAX_NDIM],
    ndim: c_int,
    low: RawValue,
    high: RawValue,
}

impl RawTensorType {
    fn zeroed() -> Self {
        RawTensorType {
            name: [0; MAX_NAME_LEN],
            scalar_type: 0,
            dtype: 0,
            shape: [0; MAX_NDIM],
            ndim: 0,
            low: RawValue { int32: 0 },
            high: RawValue { int32: 0 },
        }
    }
}

#[repr(C)]
struct RawOption {
    name: [c_char; MAX_NAME_LEN],
    dtype: c_int,
    count: c_int,
    data: *mut c_void,
}

/// Passed by value to `libenv_make`.
#[repr(C)]
struct RawOptions {
    items: *mut RawOption,
    count: c_int,
}

#[repr(C)]
struct RawBuffers {
    ob: *mut *mut c_void,
    rew: *mut f32,
    first: *mut u8,
    info: *mut *mut c_void,
    ac: *mut *mut c_void,
}

type VersionFn = unsafe extern "C" fn() -> c_int;
type MakeFn = unsafe extern "C" fn(c_int, RawOptions) -> *mut c_void;
type GetTensortypesFn = unsafe extern "C" fn(*mut c_void, c_int, *mut RawTensorType) -> c_int;
type SetBuffersFn = unsafe extern "C" fn(*mut c_void, *mut RawBuffers);
type HandleFn = unsafe extern "C" fn(*mut c_void);

// ----- the library -----

/// A loaded `libenv.so` and its entry points.
///
/// The library is never unloaded: libenv keeps process-wide state (the assets, loaded once
/// under `std::call_once`, and the `resource_root` read by the first env), and its static Qt is
/// not written to survive `dlclose`. Opening the same path again only bumps the loader's
/// reference count and yields the same code and state.
pub struct Library {
    path: PathBuf,
    make: MakeFn,
    get_tensortypes: GetTensortypesFn,
    set_buffers: SetBuffersFn,
    observe: HandleFn,
    act: HandleFn,
    close: HandleFn,
    _lib: ManuallyDrop<DlLibrary>,
}

impl std::fmt::Debug for Library {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.debug_struct("Library")
            .field("path", &self.path)
            .finish_non_exhaustive()
    }
}

fn library_error(path: &Path, reason: impl Into<String>) -> EnvError {
    EnvError::invalid("procgen library", path.display(), reason)
}

impl Library {
    /// Loads `path` with `RTLD_NOW | RTLD_LOCAL | RTLD_DEEPBIND` and checks `libenv_version() == 1`.
    pub fn open(path: &Path) -> Result<Arc<Library>, EnvError> {
        // SAFETY: dlopen runs the library's initialisers. The caller points us at procgen's
        // libenv.so (the fetch script verifies the wheel's sha256); its initialisers only set up
        // its own statics (Qt, the game registry) and are sound to run in any process.
        let lib = unsafe { DlLibrary::open(Some(path), RTLD_NOW | RTLD_LOCAL | RTLD_DEEPBIND) }
            .map_err(|e| library_error(path, format!("cannot be loaded: {e}")))?;

        fn symbol<T: Copy>(lib: &DlLibrary, path: &Path, name: &str) -> Result<T, EnvError> {
            let mut c_name = name.as_bytes().to_vec();
            c_name.push(0);
            // SAFETY: every `T` used below is the C signature of `name` in gym3's libenv.h v1. The
            // copied function pointer stays valid because the library is never unloaded.
            unsafe { lib.get::<T>(&c_name) }.map(|s| *s).map_err(|e| {
                library_error(path, format!("has no `{name}` (not a gym3 libenv?): {e}"))
            })
        }

        let version: VersionFn = symbol(&lib, path, "libenv_version")?;
        // SAFETY: `libenv_version` takes no arguments and only returns a constant.
        let got = unsafe { version() };
        if got != LIBENV_VERSION {
            return Err(library_error(
                path,
                format!("libenv_version() is {got}, expected {LIBENV_VERSION}"),
            ));
        }
        Ok(Arc::new(Library {
            path: path.to_path_buf(),
            make: symbol(&lib, path, "libenv_make")?,
            get_tensortypes: symbol(&lib, path, "libenv_get_tensortypes")?,
            set_buffers: symbol(&lib, path, "libenv_set_buffers")?,
            observe: symbol(&lib, path, "libenv_observe")?,
            act: symbol(&lib, path, "libenv_act")?,
            close: symbol(&lib, path, "libenv_close")?,
            _lib: ManuallyDrop::new(lib),
        }))
    }

    /// The file this library was loaded from.
    pub fn path(&self) -> &Path {
        &self.path
    }
}

// ----- options -----

/// The value of one libenv option, in the encoding of SPEC.md §6.3.
#[derive(Clone, Debug, PartialEq)]
pub enum OptionValue {
    /// INT32, count 1.
    Int(i32),
    /// UINT8, count 1.
    Bool(bool),
    /// UINT8, count = byte length, no NUL.
    Str(String),
}

/// Owned storage the `RawOption` data pointers point into; must outlive the `libenv_make` call.
enum Payload {
    Int(Box<i32>),
    Bool(Box<u8>),
    Str(Box<[u8]>),
}

fn raw_name(name: &str) -> Result<[c_char; MAX_NAME_LEN], EnvError> {
    if name.len() >= MAX_NAME_LEN || name.bytes().any(|b| b == 0) {
        return Err(EnvError::invalid(
            "option name",
            name,
            format!("must be under {MAX_NAME_LEN} bytes without NUL"),
        ));
    }
    let mut out = [0 as c_char; MAX_NAME_LEN];
    for (o, b) in out.iter_mut().zip(name.bytes()) {
        *o = b as c_char;
    }
    Ok(out)
}

// ----- buffers -----

/// A heap array handed to libenv by address. It is reached only through raw pointers, so that
/// libenv's writes never alias a live `Box` or reference (unlike a `Box<[T]>`, whose uniqueness
/// the compiler may rely on).
struct RawBuf<T> {
    ptr: NonNull<T>,
    len: usize,
}

impl<T: Copy + Default> RawBuf<T> {
    fn new(len: usize) -> Self {
        let boxed: Box<[T]> = vec![T::default(); len].into_boxed_slice();
        let ptr =
            NonNull::new(Box::into_raw(boxed).cast::<T>()).expect("Box::into_raw is non-null");
        RawBuf { ptr, len }
    }

    /// Address of element `i`, for libenv.
    fn at(&self, i: usize) -> *mut c_void {
        assert!(i < self.len);
        // SAFETY: `i < len`, so the offset stays inside the allocation.
        unsafe { self.ptr.as_ptr().add(i).cast() }
    }

    fn as_slice(&self) -> &[T] {
        // SAFETY: `ptr` is a live allocation of `len` initialised `T`s (from `new`). libenv only
        // writes to it while the owning `Env` is mutably borrowed (see the module docs), so no
        // write overlaps this shared borrow.
        unsafe { std::slice::from_raw_parts(self.ptr.as_ptr(), self.len) }
    }

    fn as_mut_slice(&mut self) -> &mut [T] {
        // SAFETY: as in `as_slice`; `&mut self` makes this the only Rust access, and libenv reads
        // the buffer only inside calls made after this borrow ends.
        unsafe { std::slice::from_raw_parts_mut(self.ptr.as_ptr(), self.len) }
    }
}

impl<T> Drop for RawBuf<T> {
    fn drop(&mut self) {
        // SAFETY: `ptr`/`len` came from `Box::into_raw` of a `Box<[T]>` of that length in `new`,
        // and this is the only place it is freed.
        drop(unsafe {
            Box::from_raw(std::ptr::slice_from_raw_parts_mut(
                self.ptr.as_ptr(),
                self.len,
            ))
        });
    }
}

// ----- the env -----

/// Owns a `libenv_env*`; dropping it calls `libenv_close`.
struct Handle {
    ptr: NonNull<c_void>,
    lib: Arc<Library>,
}

impl Drop for Handle {
    fn drop(&mut self) {
        // SAFETY: `ptr` came from `libenv_make` of this library and is closed exactly once, here.
        // `libenv_close` joins any stepping threads before it returns, so libenv is done with
        // the buffers before `Env` frees them (they are declared after the handle).
        unsafe { (self.lib.close)(self.ptr.as_ptr()) }
    }
}

/// One libenv instance stepping `num_envs` games, with the buffers it writes into.
///
/// Field order matters: `handle` is declared first, so it is closed before the buffers are freed.
pub struct Env {
    handle: Handle,
    num_envs: usize,
    num_actions: i32,
    spaces: Spaces,
    obs: RawBuf<u8>,
    actions: RawBuf<i32>,
    rewards: RawBuf<f32>,
    firsts: RawBuf<u8>,
    prev_level_seed: RawBuf<i32>,
    prev_level_complete: RawBuf<u8>,
    level_seed: RawBuf<i32>,
}

// SAFETY: an `Env` owns its libenv instance and buffers outright and is only used through
// `&mut self` for calls into libenv, so moving it to another thread moves all access with it.
// libenv instances have no thread affinity: distinct instances may run on distinct threads, and
// gym3 calls one instance from whichever thread holds it (SPEC.md §6.3).
unsafe impl Send for Env {}

/// The spaces [`Env`] allocates buffers for: (name, dtype, shape) per key, in tensortype order.
const OBSERVATION_LAYOUT: &[(&str, Dtype, &[usize])] = &[("rgb", Dtype::Uint8, &[64, 64, 3])];
const ACTION_LAYOUT: &[(&str, Dtype, &[usize])] = &[("action", Dtype::Int32, &[])];
const INFO_LAYOUT: &[(&str, Dtype, &[usize])] = &[
    ("prev_level_seed", Dtype::Int32, &[]),
    ("prev_level_complete", Dtype::Uint8, &[]),
    ("level_seed", Dtype::Int32, &[]),
];

impl Env {
    /// `libenv_make(num_envs, options)`, then the spaces, the buffers and a first
    /// `libenv_observe`, after which [`Env::obs`] holds every game's first frame.
    pub fn new(
        lib: Arc<Library>,
        num_envs: usize,
        options: &[(&str, OptionValue)],
    ) -> Result<Env, EnvError> {
        let num = c_int::try_from(num_envs)
            .ok()
            .filter(|&n| n > 0)
            .ok_or_else(|| EnvError::invalid("num_envs", num_envs, "must be in 1..=i32::MAX"))?;

        let payloads: Vec<Payload> = options
            .iter()
            .map(|(_, v)| match v {
                OptionValue::Int(i) => Payload::Int(Box::new(*i)),
                OptionValue::Bool(b) => Payload::Bool(Box::new(u8::from(*b))),
                OptionValue::Str(s) => Payload::Str(s.as_bytes().into()),
            })
            .collect();
        let mut items = Vec::with_capacity(options.len());
        for ((name, _), payload) in options.iter().zip(&payloads) {
            let (dtype, count, data): (c_int, usize, *const c_void) = match payload {
                Payload::Int(b) => (DTYPE_INT32, 1, (&**b as *const i32).cast()),
                Payload::Bool(b) => (DTYPE_UINT8, 1, (&**b as *const u8).cast()),
                Payload::Str(b) => (DTYPE_UINT8, b.len(), b.as_ptr().cast()),
            };
            let count = c_int::try_from(count)
                .map_err(|_| EnvError::invalid(name, count, "option value is too long"))?;
            items.push(RawOption {
                name: raw_name(name)?,
                dtype,
                count,
                // libenv only reads option data; the pointer is `*mut` because the C struct is.
                data: data.cast_mut(),
            });
        }
        let raw_options = RawOptions {
            items: items.as_mut_ptr(),
            count: c_int::try_from(items.len())
                .map_err(|_| EnvError::invalid("options", items.len(), "too many options"))?,
        };
        // SAFETY: `raw_options` points at `items.len()` initialised options whose data point into
        // `payloads`; both outlive the call, and libenv copies every value it keeps (strings into
        // std::string) before returning. The options were validated so libenv's own checks pass.
        let ptr = unsafe { (lib.make)(num, raw_options) };
        drop(items);
        drop(payloads);
        let handle = Handle {
            ptr: NonNull::new(ptr)
                .ok_or_else(|| library_error(&lib.path, "libenv_make returned NULL"))?,
            lib,
        };

        let spaces = Spaces {
            observation: query_space(&handle, SPACE_OBSERVATION)?,
            action: query_space(&handle, SPACE_ACTION)?,
            info: query_space(&handle, SPACE_INFO)?,
        };
        check_layout(
            &handle.lib.path,
            "observation",
            &spaces.observation,
            OBSERVATION_LAYOUT,
        )?;
        check_layout(&handle.lib.path, "action", &spaces.action, ACTION_LAYOUT)?;
        check_layout(&handle.lib.path, "info", &spaces.info, INFO_LAYOUT)?;
        let num_actions = match (spaces.action[0].low, spaces.action[0].high) {
            (Value::Int32(0), Value::Int32(high)) if high >= 0 => high + 1,
            (low, high) => {
                return Err(library_error(
                    &handle.lib.path,
                    format!("unexpected action range {low:?}..={high:?}"),
                ));
            }
        };

        let mut env = Env {
            handle,
            num_envs,
            num_actions,
            spaces,
            obs: RawBuf::new(num_envs * OBS_BYTES),
            actions: RawBuf::new(num_envs),
            rewards: RawBuf::new(num_envs),
            firsts: RawBuf::new(num_envs),
            prev_level_seed: RawBuf::new(num_envs),
            prev_level_complete: RawBuf::new(num_envs),
            level_seed: RawBuf::new(num_envs),
        };
        // Pointer arrays indexed [key_index * num_envs + env]; libenv copies them.
        let mut ob: Vec<*mut c_void> = (0..num_envs).map(|e| env.obs.at(e * OBS_BYTES)).collect();
        let mut ac: Vec<*mut c_void> = (0..num_envs).map(|e| env.actions.at(e)).collect();
        let mut info: Vec<*mut c_void> = (0..num_envs)
            .map(|e| env.prev_level_seed.at(e))
            .chain((0..num_envs).map(|e| env.prev_level_complete.at(e)))
            .chain((0..num_envs).map(|e| env.level_seed.at(e)))
            .collect();
        let mut buffers = RawBuffers {
            ob: ob.as_mut_ptr(),
            rew: env.rewards.at(0).cast(),
            first: env.firsts.at(0).cast(),
            info: info.as_mut_ptr(),
            ac: ac.as_mut_ptr(),
        };
        // SAFETY: the spaces were checked to be exactly the layout allocated above, so every
        // pointer addresses a buffer of the size and alignment libenv writes for its key. The
        // buffers live in `env`, which closes the handle before freeing them. libenv copies the
        // pointer arrays, which may die after the call.
        unsafe { (env.handle.lib.set_buffers)(env.handle.ptr.as_ptr(), &mut buffers) };
        env.observe();
        Ok(env)
    }

    /// Applies one action per game (`libenv_act`), then `libenv_observe`.
    pub fn act(&mut self, actions: &[i32]) -> Result<(), EnvError> {
        if actions.len() != self.num_envs {
            return Err(EnvError::invalid(
                "actions",
                format!("{} actions", actions.len()),
                format!("need one per env ({})", self.num_envs),
            ));
        }
        if let Some((i, a)) = actions
            .iter()
            .enumerate()
            .find(|(_, a)| !(0..self.num_actions).contains(*a))
        {
            return Err(EnvError::invalid(
                &format!("actions[{i}]"),
                a,
                format!("must be in 0..{}", self.num_actions),
            ));
        }
        self.actions.as_mut_slice().copy_from_slice(actions);
        // SAFETY: the handle is live and its buffers are set; every action was checked to be in
        // the range the action space declares.
        unsafe { (self.handle.lib.act)(self.handle.ptr.as_ptr()) };
        self.observe();
        Ok(())
    }

    fn observe(&mut self) {
        // SAFETY: the handle is live and its buffers are set. `libenv_observe` waits for any
        // stepping threads, so libenv is done writing when it returns.
        unsafe { (self.handle.lib.observe)(self.handle.ptr.as_ptr()) }
    }

    pub fn num_envs(&self) -> usize {
        self.num_envs
    }

    pub fn num_actions(&self) -> usize {
        self.num_actions as usize
    }

    pub fn spaces(&self) -> &Spaces {
        &self.spaces
    }

    /// `[num_envs][64][64][3]` RGB bytes, HWC row-major.
    pub fn obs(&self) -> &[u8] {
        self.obs.as_slice()
    }

    pub fn rewards(&self) -> &[f32] {
        self.rewards.as_slice()
    }

    /// 1 where the current frame starts an episode.
    pub fn firsts(&self) -> &[u8] {
        self.firsts.as_slice()
    }

    pub fn prev_level_seed(&self) -> &[i32] {
        self.prev_level_seed.as_slice()
    }

    pub fn prev_level_complete(&self) -> &[u8] {
        self.prev_level_complete.as_slice()
    }

    pub fn level_seed(&self) -> &[i32] {
        self.level_seed.as_slice()
    }
}

fn query_space(handle: &Handle, space: c_int) -> Result<Vec<TensorType>, EnvError> {
    // SAFETY: a NULL output asks only for the number of keys.
    let count =
        unsafe { (handle.lib.get_tensortypes)(handle.ptr.as_ptr(), space, std::ptr::null_mut()) };
    let count = usize::try_from(count)
        .map_err(|_| library_error(&handle.lib.path, format!("space {space} has {count} keys")))?;
    let mut raw = vec![RawTensorType::zeroed(); count];
    // SAFETY: `raw` has room for the `count` tensortypes libenv just reported for this space.
    unsafe { (handle.lib.get_tensortypes)(handle.ptr.as_ptr(), space, raw.as_mut_ptr()) };
    raw.iter()
        .map(|t| tensor_type(&handle.lib.path, t))
        .collect()
}

fn tensor_type(path: &Path, raw: &RawTensorType) -> Result<TensorType, EnvError> {
    let name_len = raw
        .name
        .iter()
        .position(|&c| c == 0)
        .unwrap_or(MAX_NAME_LEN);
    let name: String = raw.name[..name_len]
        .iter()
        .map(|&c| c as u8 as char)
        .collect();
    let bad = |what: String| library_error(path, format!("tensortype `{name}`: {what}"));
    let dtype = match raw.dtype {
        DTYPE_UINT8 => Dtype::Uint8,
        DTYPE_INT32 => Dtype::Int32,
        DTYPE_FLOAT32 => Dtype::Float32,
        d => return Err(bad(format!("unknown dtype {d}"))),
    };
    let scalar_type = match raw.scalar_type {
        SCALAR_TYPE_REAL => ScalarType::Real,
        SCALAR_TYPE_DISCRETE => ScalarType::Discrete,
        s => return Err(bad(format!("unknown scalar type {s}"))),
    };
    let ndim = usize::try_from(raw.ndim)
        .ok()
        .filter(|&n| n <= MAX_NDIM)
        .ok_or_else(|| bad(format!("ndim {}", raw.ndim)))?;
    let shape = raw.shape[..ndim]
        .iter()
        .map(|&d| usize::try_from(d).map_err(|_| bad(format!("negative dimension {d}"))))
        .collect::<Result<Vec<_>, _>>()?;
    let value = |v: RawValue| {
        // SAFETY: libenv writes the union member named by the tensortype's dtype, and every
        // member is plain data valid for any bit pattern.
        unsafe {
            match dtype {
                Dtype::Uint8 => Value::Uint8(v.uint8),
                Dtype::Int32 => Value::Int32(v.int32),
                Dtype::Float32 => Value::Float32(v.float32),
            }
        }
    };
    Ok(TensorType {
        name,
        scalar_type,
        dtype,
        shape,
        low: value(raw.low),
        high: value(raw.high),
    })
}

fn check_layout(
    path: &Path,
    space: &str,
    got: &[TensorType],
    want: &[(&str, Dtype, &[usize])],
) -> Result<(), EnvError> {
    let matches = got.len() == want.len()
        && got.iter().zip(want).all(|(g, (name, dtype, shape))| {
            g.name == *name && g.dtype == *dtype && g.shape == *shape
        });
    if matches {
        Ok(())
    } else {
        let got: Vec<_> = got.iter().map(TensorType::signature).collect();
        Err(library_error(
            path,
            format!("unexpected {space} space {got:?}, expected {want:?} (not procgen 0.10.7?)"),
        ))
    }
}
