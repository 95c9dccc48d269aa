--[[
  birotor_failsafe.lua: ArduCopter output path of the birotor failsafe (companion computer).

  The companion streams SET_ACTUATOR_CONTROL_TARGET (#139, common.xml) at its control rate:
    controls[1..4]  command of ArduPilot motor 1..4 (SERVOn_FUNCTION 33..36) as a fraction 0..1 of
                    the rotor-speed range; applied as MOT_PWM_MIN + f (MOT_PWM_MAX - MOT_PWM_MIN) us
    group_mlx       0;  target_system / target_component: this autopilot
  Why #139: it exists in common.xml, ArduPilot has no handler of its own for it (so nothing else acts
  on it), scripting receives it (mavlink:register_rx_msgid), and one 43-byte message carries all four
  motors with a timestamp; it is also what PX4 <= 1.13 takes, so the daemon encodes it one way.

  Rules:
    * only from the companion BRF_SYSID / BRF_COMPID and addressed to this vehicle; anything else is
      counted and ignored (reported in STATUSTEXT at most every 5 s);
    * NaN, infinite or out-of-range controls reject the whole message (never applied);
    * a stamped command (time_usec > 0: the vehicle sample it answers, on this autopilot's boot clock) more
      than BRF_MAX_AGE_MS from the autopilot's clock is refused (a replay from earlier in the flight or from
      another boot), and so is one older than the newest applied in this engagement (an old command replayed
      into the live stream); an unstamped one (0: the daemon's first, before it has a sample) is taken only
      until the first stamped command of an engagement.  MAVLink 2 signing on the companion's port is what
      authenticates the sender; these rules bound what a replay can do without it;
    * the first valid command while armed engages (STATUSTEXT); commands are applied only while armed
      and not in emergency stop: a disarm (the pilot's, or ArduPilot's at touchdown) or an E-stop
      while engaged sets the outputs to MOT_PWM_MIN at once and releases; each command is applied with
      SRV_Channels:set_output_pwm_chan_timeout(chan, pwm, BRF_TIMEOUT_MS), so a silent companion
      releases the motors by itself within BRF_TIMEOUT_MS;
    * while engaged ArduPilot's crash check (FS_CRASH_CHECK) is off and FLIGHT_OPTIONS bits 0 and 1
      (thrust-loss check, yaw-imbalance warning) are set, so that neither disarms nor fights the
      landing; both are restored at release (STATUSTEXT);
    * it asks to run every BRF_PERIOD_MS = 1 ms, the shortest period that still yields the scripting
      thread (0 busy-spins it: tens of kHz in SITL, a whole core), drains every queued message per loop,
      and reports its loop rate once a second as NAMED_VALUE_FLOAT "BRF_HZ" and the commands applied
      per second as "BRF_CMD".
--]]

local PARAM_KEY = 87 -- unique scripting parameter-table key
local PREFIX = "BRF_"
local MSGID = 139 -- SET_ACTUATOR_CONTROL_TARGET

assert(param:add_table(PARAM_KEY, PREFIX, 6), "BRF: could not add the parameter table")
local function add(idx, name, default)
  assert(param:add_param(PARAM_KEY, idx, name, default), "BRF: could not add " .. PREFIX .. name)
  local p = Parameter()
  assert(p:init(PREFIX .. name), "BRF: no parameter " .. PREFIX .. name)
  return p
end
--[[
  // @Param: BRF_ENABLE
  // @DisplayName: Birotor failsafe enable
  // @Description: Apply the companion computer's motor commands (SET_ACTUATOR_CONTROL_TARGET); 0 ignores every command
  // @Values: 0:Disabled,1:Enabled
  // @User: Standard
--]]
local BRF_ENABLE = add(1, "ENABLE", 1)
--[[
  // @Param: BRF_SYSID
  // @DisplayName: Birotor failsafe companion system id
  // @Description: MAVLink system id of the companion whose commands are applied (it shares the vehicle's, MAVLink convention)
  // @Range: 1 255
  // @User: Standard
--]]
local BRF_SYSID = add(2, "SYSID", 1)
--[[
  // @Param: BRF_COMPID
  // @DisplayName: Birotor failsafe companion component id
  // @Description: MAVLink component id of the companion whose commands are applied (191 is MAV_COMP_ID_ONBOARD_COMPUTER)
  // @Range: 1 255
  // @User: Standard
--]]
local BRF_COMPID = add(3, "COMPID", 191)
--[[
  // @Param: BRF_TIMEOUT_MS
  // @DisplayName: Birotor failsafe command timeout
  // @Description: The motor outputs revert to ArduPilot's this long after the companion's last command
  // @Units: ms
  // @Range: 20 1000
  // @User: Advanced
--]]
local BRF_TIMEOUT_MS = add(4, "TIMEOUT_MS", 100)
--[[
  // @Param: BRF_PERIOD_MS
  // @DisplayName: Birotor failsafe loop period
  // @Description: Time between the script's loops; 1 runs as often as the scheduler yields (0 would busy-spin the scripting thread)
  // @Units: ms
  // @Range: 1 20
  // @User: Advanced
--]]
local BRF_PERIOD_MS = add(5, "PERIOD_MS", 1)
--[[
  // @Param: BRF_MAX_AGE_MS
  // @DisplayName: Birotor failsafe command age limit
  // @Description: A stamped command (time_usec, the vehicle sample it answers) further than this from the autopilot's clock is refused as a replay
  // @Units: ms
  // @Range: 50 5000
  // @User: Advanced
--]]
local BRF_MAX_AGE_MS = add(6, "MAX_AGE_MS", 500)

mavlink:init(8, 1)
assert(mavlink:register_rx_msgid(MSGID), "BRF: could not register message 139")

local function pget(...)
  for _, name in ipairs({ ... }) do
    local v = param:get(name)
    if v ~= nil then
      return v
    end
  end
  return nil
end

local motor_chan = {}
for i = 1, 4 do
  motor_chan[i] = SRV_Channels:find_channel(32 + i) -- Motor1..4
end

local engaged = false
local saved = {}
local last_cmd_ms = 0
local newest_us = 0 -- the newest time_usec applied in this engagement (0: none stamped yet)
local loops, cmds, rejected, last_report_ms, last_reject_text_ms = 0, 0, 0, 0, 0
local last_reason = ""

local function text(sev, s)
  gcs:send_text(sev, "BRF: " .. s)
end

local function engage(sysid, compid)
  saved.crash = param:get("FS_CRASH_CHECK")
  saved.options = param:get("FLIGHT_OPTIONS")
  if saved.crash ~= nil then
    param:set("FS_CRASH_CHECK", 0)
  end
  if saved.options ~= nil then
    param:set("FLIGHT_OPTIONS", math.floor(saved.options) | 3)
  end
  engaged = true
  text(2, string.format("engaged by %d/%d, checks off", sysid, compid))
end

local function restore()
  newest_us = 0
  if saved.crash ~= nil then
    param:set("FS_CRASH_CHECK", saved.crash)
  end
  if saved.options ~= nil then
    param:set("FLIGHT_OPTIONS", saved.options)
  end
  engaged = false
end

local function pwm_range()
  local lo, hi = pget("MOT_PWM_MIN") or 0, pget("MOT_PWM_MAX") or 0
  if hi <= lo then
    lo, hi = 1000, 2000
  end
  return lo, hi
end

local function stop_motors(why)
  local lo = pwm_range()
  for i = 1, 4 do
    if motor_chan[i] ~= nil then
      SRV_Channels:set_output_pwm_chan_timeout(motor_chan[i], math.floor(lo), math.floor(BRF_TIMEOUT_MS:get()))
    end
  end
  restore()
  text(2, why .. ": motors stopped, released")
end

local function release(age_ms)
  restore()
  text(2, string.format("released after %d ms silence", age_ms))
end

local function reject(reason)
  rejected = rejected + 1
  last_reason = reason
end

local function handle(msg)
  local sysid, compid = string.byte(msg, 8), string.byte(msg, 9)
  if sysid ~= math.floor(BRF_SYSID:get()) or compid ~= math.floor(BRF_COMPID:get()) then
    return reject(string.format("from %d/%d", sysid, compid))
  end
  if BRF_ENABLE:get() < 1 then
    return reject("BRF_ENABLE 0")
  end
  -- payload (zero-filled to full length): time_usec u64 @13, controls float[8] @21, group_mlx @53,
  -- target_system @54, target_component @55
  local c1, c2, c3, c4 = string.unpack("<ffff", msg, 21)
  local group, tsys, tcomp = string.byte(msg, 53, 55)
  local me = pget("MAV_SYSID", "SYSID_THISMAV") or 1
  if tsys ~= me or (tcomp ~= 1 and tcomp ~= 0) or group ~= 0 then
    return reject(string.format("to %d/%d group %d", tsys, tcomp, group))
  end
  local c = { c1, c2, c3, c4 }
  for i = 1, 4 do
    local v = c[i]
    if not (v >= 0.0 and v <= 1.0) then -- NaN fails too
      return reject(string.format("controls[%d] %s", i - 1, tostring(v)))
    end
  end
  local t_us = string.unpack("<i8", msg, 13)
  if t_us ~= 0 then
    local age_ms = millis():toint() - t_us // 1000
    if math.abs(age_ms) > BRF_MAX_AGE_MS:get() then
      return reject(string.format("stale by %d ms", age_ms))
    end
    if t_us < newest_us then
      return reject(string.format("replayed, %d us old", newest_us - t_us))
    end
  elseif newest_us ~= 0 then
    return reject("unstamped after stamped")
  end
  if not arming:is_armed() or SRV_Channels:get_emergency_stop() then
    return reject(arming:is_armed() and "E-stop" or "not armed")
  end
  if not engaged then
    engage(sysid, compid)
  end
  local lo, hi = pwm_range()
  local timeout = math.floor(BRF_TIMEOUT_MS:get())
  for i = 1, 4 do
    if motor_chan[i] ~= nil then
      SRV_Channels:set_output_pwm_chan_timeout(motor_chan[i], math.floor(lo + c[i] * (hi - lo) + 0.5), timeout)
    end
  end
  if t_us > newest_us then
    newest_us = t_us
  end
  cmds = cmds + 1
  last_cmd_ms = millis():toint()
end

local function update()
  loops = loops + 1
  while true do
    local msg = mavlink:receive_chan()
    if msg == nil then
      break
    end
    if string.unpack("<I3", msg, 10) == MSGID then
      handle(msg)
    end
  end
  local now = millis():toint()
  if engaged and not arming:is_armed() then
    stop_motors("disarmed")
  elseif engaged and SRV_Channels:get_emergency_stop() then
    stop_motors("E-stop")
  elseif engaged and now - last_cmd_ms > BRF_TIMEOUT_MS:get() then
    release(now - last_cmd_ms)
  end
  if rejected > 0 and now - last_reject_text_ms >= 5000 then
    text(4, string.format("ignored %d, last %s", rejected, last_reason))
    rejected = 0
    last_reject_text_ms = now
  end
  if now - last_report_ms >= 1000 then
    if last_report_ms > 0 then
      local dt = (now - last_report_ms) / 1000.0
      gcs:send_named_float("BRF_HZ", loops / dt)
      gcs:send_named_float("BRF_CMD", cmds / dt)
    end
    loops, cmds, last_report_ms = 0, 0, now
  end
  return update, math.floor(BRF_PERIOD_MS:get())
end

for i = 1, 4 do
  if motor_chan[i] == nil then
    text(3, string.format("no output for Motor%d (function %d)", i, 32 + i))
  end
end
text(6, string.format("loaded, companion %d/%d, %d ms", BRF_SYSID:get(), BRF_COMPID:get(), BRF_TIMEOUT_MS:get()))
return update, 0
