// =====================================================================================================
//  BUILDS ONLY IN KUKA SUNRISE WORKBENCH: needs the Sunrise.OS RoboticsAPI and the FRI option package
//  (com.kuka.connectivity.fastRobotInterface). Not compiled or run by spinemotion's build or tests;
//  on the mock rig `spinemotion.mock_hw.kuka.sunrise_server` plays this application's part.
//
//  The robot side of spinemotion's Sunrise channel (docs/sunrise_protocol.md): a TCP line protocol on
//  port 30001, one request per line "<id> <verb> key=value ...", answered "<id> done ..." or
//  "<id> error <reason>". SI units; the FRI send period in milliseconds.
// =====================================================================================================
package application;

import static com.kuka.roboticsAPI.motionModel.BasicMotions.ptp;

import java.io.BufferedReader;
import java.io.IOException;
import java.io.InputStreamReader;
import java.io.OutputStreamWriter;
import java.io.Writer;
import java.net.ServerSocket;
import java.net.Socket;
import java.net.SocketTimeoutException;
import java.net.URLDecoder;
import java.net.URLEncoder;
import java.util.HashMap;
import java.util.Locale;
import java.util.Map;
import java.util.concurrent.TimeUnit;

import javax.inject.Inject;
import javax.inject.Named;

import com.kuka.connectivity.fastRobotInterface.ClientCommandMode;
import com.kuka.connectivity.fastRobotInterface.FRIChannelInformation;
import com.kuka.connectivity.fastRobotInterface.FRIConfiguration;
import com.kuka.connectivity.fastRobotInterface.FRIJointOverlay;
import com.kuka.connectivity.fastRobotInterface.FRISession;
import com.kuka.connectivity.fastRobotInterface.FRISessionState;
import com.kuka.roboticsAPI.applicationModel.RoboticsAPIApplication;
import com.kuka.roboticsAPI.deviceModel.JointPosition;
import com.kuka.roboticsAPI.deviceModel.LBR;
import com.kuka.roboticsAPI.geometricModel.CartDOF;
import com.kuka.roboticsAPI.geometricModel.Tool;
import com.kuka.roboticsAPI.motionModel.IMotionContainer;
import com.kuka.roboticsAPI.motionModel.PositionHold;
import com.kuka.roboticsAPI.motionModel.controlModeModel.AbstractMotionControlMode;
import com.kuka.roboticsAPI.motionModel.controlModeModel.CartesianImpedanceControlMode;
import com.kuka.roboticsAPI.motionModel.controlModeModel.JointImpedanceControlMode;
import com.kuka.roboticsAPI.motionModel.controlModeModel.PositionControlMode;
import com.kuka.roboticsAPI.sensorModel.ForceSensorData;

public class SpinemotionFriApp extends RoboticsAPIApplication {

    private static final int PORT = 30001;
    private static final int PROTOCOL_VERSION = 1;
    private static final int FRI_PORT = 30200;

    @Inject
    private LBR lbr;

    @Inject
    @Named("Probe")
    private Tool probe;

    private FRISession friSession;
    private IMotionContainer overlayMotion;
    private IMotionContainer ptpMotion;
    private String lastError = "";
    private double[] jointStiffness = {1000, 1000, 1000, 1000, 1000, 1000, 1000};
    private double[] jointDamping = {0.7, 0.7, 0.7, 0.7, 0.7, 0.7, 0.7};
    private double[] cartStiffness = {2000, 2000, 2000, 200, 200, 200};
    private double cartDamping = 0.7;
    private volatile boolean running = true;

    /** A request the PC may act on: the reason travels back as "<id> error <reason>". */
    private static class Rejected extends Exception {
        private static final long serialVersionUID = 1L;

        Rejected(String reason) {
            super(reason);
        }
    }

    @Override
    public void initialize() {
        probe.attachTo(lbr.getFlange());
    }

    @Override
    public void run() {
        ServerSocket server = null;
        try {
            server = new ServerSocket(PORT);
            server.setSoTimeout(1000);
            getLogger().info("spinemotion channel listening on TCP " + PORT);
            while (running) {
                Socket socket;
                try {
                    socket = server.accept();
                } catch (SocketTimeoutException idle) {
                    continue;
                }
                serve(socket);
            }
        } catch (IOException err) {
            getLogger().error("spinemotion channel: " + err.getMessage());
        } finally {
            closeFri();
            if (server != null) {
                try {
                    server.close();
                } catch (IOException ignored) {
                    // closing anyway
                }
            }
        }
    }

    private void serve(Socket socket) throws IOException {
        socket.setTcpNoDelay(true);
        BufferedReader in = new BufferedReader(new InputStreamReader(socket.getInputStream(), "US-ASCII"));
        Writer out = new OutputStreamWriter(socket.getOutputStream(), "US-ASCII");
        try {
            String line;
            while (running && (line = in.readLine()) != null) {
                String reply = answer(line.trim());
                out.write(reply + "\n");
                out.flush();
                if (line.contains(" bye")) {
                    break;
                }
            }
        } finally {
            socket.close();
        }
    }

    private String answer(String line) {
        String[] parts = line.split(" ");
        String id = parts.length > 0 ? parts[0] : "0";
        if (parts.length < 2 || !id.matches("[0-9]+")) {
            return "0 error bad request: expected '<id> <verb> ...'";
        }
        Map<String, String> args = new HashMap<String, String>();
        for (int i = 2; i < parts.length; i++) {
            int eq = parts[i].indexOf('=');
            if (eq <= 0) {
                return id + " error bad argument " + parts[i] + ": expected key=value";
            }
            args.put(parts[i].substring(0, eq), decode(parts[i].substring(eq + 1)));
        }
        try {
            return id + " done" + dispatch(parts[1], args);
        } catch (Rejected err) {
            return id + " error " + err.getMessage();
        } catch (RuntimeException err) {  // Sunrise reports motion and safety errors this way
            lastError = parts[1] + ": " + err.getMessage();
            return id + " error " + lastError;
        }
    }

    private String dispatch(String verb, Map<String, String> a) throws Rejected {
        if (verb.equals("hello")) {
            return " protocol=" + PROTOCOL_VERSION + " robot=LBR_iiwa_14_R820 app=SpinemotionFriApp/1";
        } else if (verb.equals("status")) {
            return status();
        } else if (verb.equals("fri_start")) {
            return friStart(a);
        } else if (verb.equals("fri_stop")) {
            closeFri();
            return " fri=IDLE";
        } else if (verb.equals("joint_imp")) {
            requireNotCommanding("joint_imp");
            double[] k = vector(a, "stiffness", 7);
            double[] d = vector(a, "damping", 7);
            for (int j = 0; j < 7; j++) {
                if (k[j] < 0 || k[j] > 5000) throw new Rejected("stiffness must be within 0..5000 Nm/rad");
                if (d[j] < 0.1 || d[j] > 1.0) throw new Rejected("damping ratio must be within 0.1..1.0");
            }
            jointStiffness = k;
            jointDamping = d;
            return "";
        } else if (verb.equals("cart_imp")) {
            requireNotCommanding("cart_imp");
            double[] k = vector(a, "stiffness", 6);
            double d = number(a, "damping");
            for (int j = 0; j < 6; j++) {
                double max = j < 3 ? 5000 : 300;
                if (k[j] < 0 || k[j] > max) throw new Rejected("stiffness within 0..5000 N/m and 0..300 Nm/rad");
            }
            if (d < 0.1 || d > 1.0) throw new Rejected("damping ratio must be within 0.1..1.0");
            cartStiffness = k;
            cartDamping = d;
            return "";
        } else if (verb.equals("ptp")) {
            return ptpMove(a);
        } else if (verb.equals("hold")) {
            stopMotions();
            return "";
        } else if (verb.equals("force")) {
            // the wrench the environment applies at the probe, oriented in the robot base frame
            ForceSensorData data = lbr.getExternalForceTorque(probe.getDefaultMotionFrame(), lbr.getRootFrame());
            return " force=" + data.getForce().getX() + "," + data.getForce().getY() + "," + data.getForce().getZ()
                + " torque=" + data.getTorque().getX() + "," + data.getTorque().getY() + ","
                + data.getTorque().getZ() + " frame=probe";
        } else if (verb.equals("bye")) {
            return "";
        }
        throw new Rejected("unknown verb '" + verb + "'");
    }

    private String friStart(Map<String, String> a) throws Rejected {
        if (friSession != null) {
            throw new Rejected("an FRI session is already open (" + sessionState() + "); fri_stop first");
        }
        if (ptpMotion != null && !ptpMotion.isFinished()) {
            throw new Rejected("a PTP motion is running");
        }
        int periodMs = (int) number(a, "period_ms");
        int multiplier = a.containsKey("multiplier") ? (int) number(a, "multiplier") : 1;
        double timeoutS = a.containsKey("timeout_s") ? number(a, "timeout_s") : 10.0;
        String control = a.containsKey("control") ? a.get("control") : "position";
        String command = a.containsKey("command") ? a.get("command") : "joint_position";
        String client = required(a, "client");
        String host = client.substring(0, client.lastIndexOf(':'));
        int port = Integer.parseInt(client.substring(client.lastIndexOf(':') + 1));
        if (periodMs < 1 || periodMs > 100) throw new Rejected("send period " + periodMs + " ms outside 1..100 ms");
        ClientCommandMode mode = commandMode(command);
        if (mode == ClientCommandMode.TORQUE && periodMs > 5) {
            throw new Rejected("torque command mode needs a send period <= 5 ms");
        }
        if (control.equals("position") && mode != ClientCommandMode.POSITION) {
            throw new Rejected("torque and wrench command modes need an impedance control mode");
        }

        FRIConfiguration config = FRIConfiguration.createRemoteConfiguration(lbr, host);
        config.setSendPeriodMilliSec(periodMs);
        config.setReceiveMultiplier(multiplier);
        config.setPortOnRemote(port);
        config.setPortOnController(FRI_PORT);
        friSession = new FRISession(config);
        try {
            friSession.await((long) (timeoutS * 1000), TimeUnit.MILLISECONDS);
        } catch (Exception timeout) {
            String state = sessionState();
            closeFri();
            throw new Rejected("FRI quality not GOOD within " + timeoutS + " s (session " + state
                + "); is the client answering on that port?");
        }
        FRIJointOverlay overlay = new FRIJointOverlay(friSession, mode);
        PositionHold hold = new PositionHold(controlMode(control), -1, TimeUnit.SECONDS);
        lastError = "";
        overlayMotion = lbr.moveAsync(hold.addMotionOverlay(overlay));
        long deadline = System.currentTimeMillis() + (long) (timeoutS * 1000);
        while (System.currentTimeMillis() < deadline) {
            if (friSession.getFRIChannelInformation().getFRISessionState() == FRISessionState.COMMANDING_ACTIVE) {
                return " fri=COMMANDING_ACTIVE";
            }
            if (overlayMotion.isFinished()) {  // the controller aborted the overlay (quality, limits)
                String state = sessionState();
                String error = overlayMotion.hasError() ? overlayMotion.getErrorMessage() : "no reason given";
                closeFri();
                throw new Rejected("overlay aborted before COMMANDING_ACTIVE (session " + state + "): " + error);
            }
            sleep(5);
        }
        String state = sessionState();
        closeFri();
        throw new Rejected("overlay did not become COMMANDING_ACTIVE within " + timeoutS + " s (session "
            + state + "); the client must mirror the IPO");
    }

    private String ptpMove(Map<String, String> a) throws Rejected {
        requireNotCommanding("ptp");
        double[] q = vector(a, "q", 7);
        double speed = a.containsKey("speed") ? number(a, "speed") : 0.2;
        if (speed <= 0 || speed > 1) throw new Rejected("relative speed " + speed + " outside (0, 1]");
        JointPosition target = new JointPosition(q);
        long started = System.currentTimeMillis();
        ptpMotion = lbr.moveAsync(ptp(target).setJointVelocityRel(speed));
        ptpMotion.await();
        if (ptpMotion.hasError()) {
            throw new Rejected("ptp: " + ptpMotion.getErrorMessage());
        }
        return " duration_s=" + (System.currentTimeMillis() - started) / 1000.0;
    }

    private String status() {
        JointPosition q = lbr.getCurrentJointPosition();
        StringBuilder joints = new StringBuilder();
        for (int j = 0; j < q.getAxisCount(); j++) {
            joints.append(j == 0 ? "" : ",").append(q.get(j));
        }
        String motion = overlayMotion != null && !overlayMotion.isFinished() ? "overlay"
            : (ptpMotion != null && !ptpMotion.isFinished() ? "ptp" : "idle");
        if (overlayMotion != null && overlayMotion.isFinished() && overlayMotion.hasError()) {
            lastError = "FRI overlay aborted: " + overlayMotion.getErrorMessage();
        }
        String quality = friSession == null ? "POOR"
            : friSession.getFRIChannelInformation().getQuality().name();
        String control = overlayMotion != null && !overlayMotion.isFinished() ? "OVERLAY" : "POSITION";
        String safety = lbr.getSafetyState().getSafetyStopSignal().name();
        return " fri=" + sessionState() + " quality=" + quality + " control=" + control + " safety=" + safety
            + " motion=" + motion + " q=" + joints + " error=" + encode(lastError);
    }

    private AbstractMotionControlMode controlMode(String name) throws Rejected {
        if (name.equals("position")) {
            return new PositionControlMode();
        } else if (name.equals("joint_imp")) {
            JointImpedanceControlMode mode = new JointImpedanceControlMode(jointStiffness);
            mode.setDamping(jointDamping);
            return mode;
        } else if (name.equals("cart_imp")) {
            CartesianImpedanceControlMode mode = new CartesianImpedanceControlMode();
            CartDOF[] dofs = {CartDOF.X, CartDOF.Y, CartDOF.Z, CartDOF.A, CartDOF.B, CartDOF.C};
            for (int j = 0; j < 6; j++) {
                mode.parametrize(dofs[j]).setStiffness(cartStiffness[j]);
            }
            mode.parametrize(CartDOF.ALL).setDamping(cartDamping);
            return mode;
        }
        throw new Rejected("control mode '" + name + "'; expected position, joint_imp or cart_imp");
    }

    private static ClientCommandMode commandMode(String name) throws Rejected {
        if (name.equals("joint_position")) return ClientCommandMode.POSITION;
        if (name.equals("torque")) return ClientCommandMode.TORQUE;
        if (name.equals("wrench")) return ClientCommandMode.WRENCH;
        throw new Rejected("command mode '" + name + "'; expected joint_position, torque or wrench");
    }

    private void requireNotCommanding(String verb) throws Rejected {
        if (overlayMotion != null && !overlayMotion.isFinished()) {
            throw new Rejected(verb.equals("ptp") ? "an FRI overlay is commanding the robot; fri_stop first"
                : "cannot change impedance while FRI commands");
        }
    }

    private void stopMotions() {
        if (overlayMotion != null && !overlayMotion.isFinished()) overlayMotion.cancel();
        if (ptpMotion != null && !ptpMotion.isFinished()) ptpMotion.cancel();
    }

    private void closeFri() {
        if (overlayMotion != null && !overlayMotion.isFinished()) overlayMotion.cancel();
        overlayMotion = null;
        if (friSession != null) {
            friSession.close();
            friSession = null;
        }
    }

    private String sessionState() {
        if (friSession == null) return "IDLE";
        FRIChannelInformation info = friSession.getFRIChannelInformation();
        return info.getFRISessionState().name();
    }

    private static String required(Map<String, String> a, String key) throws Rejected {
        String value = a.get(key);
        if (value == null) throw new Rejected("missing argument '" + key + "'");
        return value;
    }

    private static double number(Map<String, String> a, String key) throws Rejected {
        try {
            return Double.parseDouble(required(a, key));
        } catch (NumberFormatException err) {
            throw new Rejected(key + ": '" + a.get(key) + "' is not a number");
        }
    }

    private static double[] vector(Map<String, String> a, String key, int n) throws Rejected {
        String[] items = required(a, key).split(",");
        if (items.length != n) throw new Rejected(key + ": expected " + n + " values, got " + items.length);
        double[] out = new double[n];
        for (int i = 0; i < n; i++) {
            try {
                out[i] = Double.parseDouble(items[i]);
            } catch (NumberFormatException err) {
                throw new Rejected(key + ": '" + items[i] + "' is not a number");
            }
        }
        return out;
    }

    private static String decode(String text) {
        try {
            return URLDecoder.decode(text, "US-ASCII");
        } catch (IOException err) {
            return text;
        }
    }

    private static String encode(String text) {
        try {
            return URLEncoder.encode(text, "US-ASCII").replace("+", "%20");
        } catch (IOException err) {
            return "unencodable";
        }
    }

    private static void sleep(long ms) {
        try {
            Thread.sleep(ms);
        } catch (InterruptedException err) {
            Thread.currentThread().interrupt();
        }
    }

    @Override
    public void dispose() {
        running = false;
        closeFri();
        super.dispose();
    }

    static {
        Locale.setDefault(Locale.ROOT);  // decimal points, never commas, in every number we send
    }
}
